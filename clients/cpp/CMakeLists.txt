# C++17 client of dmg.v1.DmgService: the `dmg_client` library (keys files, a thread-safe frame
# buffer, the streaming call) and the `dmg_cpp` CLI. Builds against the system's gRPC and
# protobuf (Debian: libgrpc++-dev protobuf-compiler-grpc nlohmann-json3-dev cmake):
#   cmake -S clients/cpp -B clients/cpp/build && cmake --build clients/cpp/build -j2
# The C++ code of proto/dmg/v1/dmg.proto is generated into the build folder, never committed.
cmake_minimum_required(VERSION 3.16)
project(dmg_cpp_client LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Threads REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(PROTO_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/../../proto)
set(PROTO_FILE ${PROTO_ROOT}/dmg/v1/dmg.proto)
set(GEN_DIR ${CMAKE_CURRENT_BINARY_DIR}/gen)
set(GEN_SRCS ${GEN_DIR}/dmg/v1/dmg.pb.cc ${GEN_DIR}/dmg/v1/dmg.grpc.pb.cc)
set(GEN_HDRS ${GEN_DIR}/dmg/v1/dmg.pb.h ${GEN_DIR}/dmg/v1/dmg.grpc.pb.h)
file(MAKE_DIRECTORY ${GEN_DIR})
add_custom_command(
  OUTPUT ${GEN_SRCS} ${GEN_HDRS}
  COMMAND protobuf::protoc
  ARGS --proto_path=${PROTO_ROOT} --cpp_out=${GEN_DIR} --grpc_out=${GEN_DIR}
       --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN} ${PROTO_FILE}
  DEPENDS ${PROTO_FILE}
  COMMENT "protoc: dmg/v1/dmg.proto -> C++ and gRPC stubs")

add_library(dmg_client
  ${GEN_SRCS}
  src/frame_buffer.cc
  src/keys.cc
  src/client.cc)
target_include_directories(dmg_client PUBLIC
  ${CMAKE_CURRENT_SOURCE_DIR}/include ${GEN_DIR})
target_link_libraries(dmg_client PUBLIC
  gRPC::grpc++ protobuf::libprotobuf nlohmann_json::nlohmann_json Threads::Threads)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  # Warnings for our sources only; the generated code is not ours to fix.
  set_source_files_properties(src/frame_buffer.cc src/keys.cc src/client.cc src/main.cc
    src/buffer_check.cc PROPERTIES COMPILE_OPTIONS "-Wall;-Wextra;-Wpedantic")
endif()

add_executable(dmg_cpp src/main.cc)
target_link_libraries(dmg_cpp PRIVATE dmg_client)

# Self-check of the frame buffer (sampling, concurrent reader and writer); no server needed.
add_executable(dmg_cpp_buffer_check src/buffer_check.cc)
target_link_libraries(dmg_cpp_buffer_check PRIVATE dmg_client)
