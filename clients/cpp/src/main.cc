// dmg_cpp: run one Synthesize call from a keys file (the format of `dmg synth --keys`) and
// print one JSON line per streamed message (header, one per pair, summary) on stdout.
// Any error: one line on stderr, exit 1 (the call failed: gRPC status name and message) or
// 2 (bad arguments or keys file: the field is named).
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include <unistd.h>

#include <nlohmann/json.hpp>

#include "dmg/client.h"
#include "dmg/keys.h"

namespace {

using json = nlohmann::ordered_json;  // keys in the order written: "type" first

const char* kUsage =
    "usage: dmg_cpp --server HOST:PORT --keys KEYS.json [--frames-out FILE] [--timeout-s S]\n"
    "               [--cancel-after-pairs N] [--tls] [--tls-ca PEM] [--client-cert PEM\n"
    "               --client-key PEM] [--tls-server-name NAME] [--token-file FILE]\n"
    "\n"
    "Streams the in-between of KEYS.json from a dmg-server and prints one JSON line per\n"
    "message: {\"type\": \"header\"|\"pair\"|\"summary\", ...}.\n"
    "  --frames-out FILE       write every frame as raw little-endian float32: local rotations\n"
    "                          (F, J, 4) w-first, then root positions (F, 3) metres\n"
    "  --timeout-s S           deadline of the call, seconds\n"
    "  --cancel-after-pairs N  cancel the call once N pairs arrived (exits CANCELLED)\n"
    "  --tls                   TLS with the system's CAs (implied by --tls-ca)\n"
    "  --tls-ca PEM            CA bundle that signed the server's certificate\n"
    "  --client-cert/--client-key PEM  client certificate and key (mTLS)\n"
    "  --tls-server-name NAME  name to check the server's certificate against\n"
    "  --token-file FILE       bearer token file (default $DMG_TOKEN)\n";

[[noreturn]] void fail(int code, const std::string& message) {
  std::cerr << "dmg_cpp: " << message << std::endl;
  std::exit(code);
}

double unix_time_s() {
  using namespace std::chrono;
  return duration<double>(system_clock::now().time_since_epoch()).count();
}

void emit(const json& line) { std::cout << line.dump() << '\n' << std::flush; }

// Raw float32 file, written to a temporary name then renamed (no half-written file).
void write_frames(const std::string& path, const dmg::FrameBuffer& buffer) {
  std::vector<float> rot, pos;
  buffer.copy_frames(rot, pos);
  const std::string tmp = path + ".tmp" + std::to_string(::getpid());
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    out.write(reinterpret_cast<const char*>(rot.data()), std::streamsize(rot.size() * 4));
    out.write(reinterpret_cast<const char*>(pos.data()), std::streamsize(pos.size() * 4));
    out.flush();
    if (!out) {
      std::remove(tmp.c_str());
      fail(1, "--frames-out: cannot write " + path);
    }
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    std::remove(tmp.c_str());
    fail(1, "--frames-out: cannot write " + path);
  }
}

double number_arg(const std::string& flag, const std::string& value) {
  try {
    size_t used = 0;
    const double v = std::stod(value, &used);
    if (used == value.size() && v >= 0) return v;
  } catch (const std::exception&) {
  }
  fail(2, flag + ": must be a non-negative number, got '" + value + "'");
}

}  // namespace

int main(int argc, char** argv) {
  dmg::ConnectionOptions conn;
  std::string keys_path, frames_out, token_file;
  double timeout_s = 0.0;
  int cancel_after = -1;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      return 0;
    }
    if (a == "--tls") {
      conn.tls = true;
      continue;
    }
    if (i + 1 >= argc) fail(2, a.rfind("--", 0) == 0 ? a + ": missing value" : "unexpected argument '" + a + "'");
    const std::string v = argv[++i];
    if (a == "--server") conn.target = v;
    else if (a == "--keys") keys_path = v;
    else if (a == "--frames-out") frames_out = v;
    else if (a == "--timeout-s") timeout_s = number_arg(a, v);
    else if (a == "--cancel-after-pairs") cancel_after = int(number_arg(a, v));
    else if (a == "--tls-ca") conn.tls_ca_file = v;
    else if (a == "--client-cert") conn.client_cert_file = v;
    else if (a == "--client-key") conn.client_key_file = v;
    else if (a == "--tls-server-name") conn.tls_server_name = v;
    else if (a == "--token-file") token_file = v;
    else fail(2, "unknown option '" + a + "' (see --help)");
  }
  if (conn.target.empty()) fail(2, "--server: missing (HOST:PORT)");
  if (keys_path.empty()) fail(2, "--keys: missing (a keys JSON file)");

  dmg::v1::SynthesizeRequest request;
  try {
    request = dmg::load_keys(keys_path);
  } catch (const dmg::KeysError& e) {
    fail(2, std::string("bad keys file: ") + e.what());
  }
  std::unique_ptr<dmg::Client> client;
  try {
    conn.token = dmg::load_token(token_file);
    client = std::make_unique<dmg::Client>(conn);
  } catch (const std::exception& e) {
    fail(2, e.what());
  }

  dmg::FrameBuffer buffer;
  const auto t0 = std::chrono::steady_clock::now();
  auto elapsed_s = [&] {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  };
  auto on_message = [&](const dmg::v1::SynthesizeResponse& msg) {
    json line;
    if (msg.has_header()) {
      const auto& h = msg.header();
      line = {{"type", "header"}, {"pair_count", h.pair_count()},
              {"keyframe_count", h.keyframe_count()}, {"fps", h.fps()},
              {"joints", h.skeleton().joint_names_size()}};
    } else if (msg.has_pair()) {
      const auto& p = msg.pair();
      line = {{"type", "pair"}, {"pair_index", p.pair_index()}, {"start_frame", p.start_frame()},
              {"frame_count", p.frame_count()}, {"connected", p.connected()},
              {"compute_time_s", p.compute_time_s()},
              {"stop_reason", p.pair_diagnostics().stop_reason()},
              {"frames_available", buffer.frames_available()}};
    } else if (msg.has_summary()) {
      const auto& s = msg.summary();
      line = {{"type", "summary"}, {"pair_count", s.pair_count()},
              {"connected_pair_count", s.connected_pair_count()},
              {"unconnected_pair_indices", std::vector<int>(s.unconnected_pair_indices().begin(),
                                                            s.unconnected_pair_indices().end())},
              {"frame_count", s.frame_count()}, {"compute_time_s", s.compute_time_s()},
              {"queue_time_s", s.queue_time_s()}};
    } else {
      return;  // a kind this client does not know
    }
    line["received_at"] = unix_time_s();
    line["elapsed_s"] = elapsed_s();
    emit(line);
  };

  // The call runs on its own thread, as in an engine; this thread plays the game thread that
  // cancels it on demand.
  dmg::SynthesisJob job(*client, std::move(request), buffer, on_message, timeout_s);
  if (cancel_after >= 0) {
    while (!job.done() && !buffer.wait_for_pairs(cancel_after, std::chrono::milliseconds(100))) {
    }
    if (buffer.pairs_received() >= cancel_after) job.cancel();
  }
  const grpc::Status status = job.wait();
  if (!status.ok()) {
    const std::string& field = job.field();
    std::string message = status.error_message();
    if (!field.empty() && message.rfind(field + ":", 0) != 0) message = field + ": " + message;
    fail(1, conn.target + ": " + dmg::status_code_name(status.error_code()) + ": " + message);
  }
  if (!frames_out.empty()) write_frames(frames_out, buffer);
  return 0;
}
