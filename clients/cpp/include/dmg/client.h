// A C++ client of dmg.v1.DmgService: one connection (plaintext, TLS with a CA file, mTLS with a
// client certificate, an optional bearer token) and the streaming Synthesize call into a
// FrameBuffer, cancellable from any thread.
//
//   dmg::Client client({"localhost:50051"});
//   dmg::FrameBuffer buffer;
//   dmg::SynthesisJob job(client, dmg::load_keys("keys.json"), buffer);  // runs on its thread
//   ... animation thread: buffer.sample(t, pose) ...
//   job.cancel();             // on demand (ClientContext::TryCancel); the server stops work
//   grpc::Status st = job.wait();
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include <grpcpp/grpcpp.h>

#include "dmg/frame_buffer.h"
#include "dmg/v1/dmg.grpc.pb.h"

namespace dmg {

constexpr const char* kTokenEnv = "DMG_TOKEN";
constexpr const char* kFieldMetadataKey = "dmg-field";
constexpr int kMaxMessageBytes = 64 * 1024 * 1024;

struct ConnectionOptions {
  std::string target;           // HOST:PORT or a gRPC target URI (dns:///name:port)
  bool tls = false;             // TLS with the system's roots (implied by tls_ca_file)
  std::string tls_ca_file;      // PEM CA bundle that signed the server's certificate
  std::string client_cert_file; // PEM client certificate (mTLS), with client_key_file
  std::string client_key_file;
  std::string tls_server_name;  // name to check the certificate against (default: the host)
  std::string token;            // bearer token sent as `authorization: Bearer <token>`; "" none
};

// The bearer token: the first line of `token_file` if given, else $DMG_TOKEN, else "".
// Throws std::runtime_error naming the file when it cannot be read or is empty.
std::string load_token(const std::string& token_file);

// Cancels one call from any thread (before, during or after it runs).
class CallControl {
 public:
  void cancel();
  bool cancelled() const;

 private:
  friend class Client;
  void attach(grpc::ClientContext* context);
  void detach();
  mutable std::mutex mutex_;
  grpc::ClientContext* context_ = nullptr;
  bool cancelled_ = false;
};

// What the stream delivered, for the caller's report.
using MessageCallback = std::function<void(const v1::SynthesizeResponse&)>;

class Client {
 public:
  // Throws std::runtime_error naming the file when a PEM file cannot be read.
  explicit Client(const ConnectionOptions& options);

  // Runs one Synthesize call to its end on this thread: the header and every pair go into
  // `buffer` (reset first, start time = the first key's), then `on_message` sees the message.
  // `deadline_s` > 0 sets the call's deadline. Returns the call's status (OK, or the server's
  // code and message; the offending field, if any, is in `field`).
  grpc::Status synthesize(const v1::SynthesizeRequest& request, FrameBuffer& buffer,
                          const MessageCallback& on_message = {}, CallControl* control = nullptr,
                          double deadline_s = 0.0, std::string* field = nullptr);

  grpc::Status describe(v1::DescribeDatabaseResponse& out, bool omit_clips = true,
                        double deadline_s = 0.0);

 private:
  void prepare(grpc::ClientContext& context, double deadline_s) const;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DmgService::Stub> stub_;
  std::string token_;
};

// One Synthesize call on a thread of its own: an engine's game thread starts it, its animation
// thread samples the buffer, and either may cancel it.
class SynthesisJob {
 public:
  SynthesisJob(Client& client, v1::SynthesizeRequest request, FrameBuffer& buffer,
               MessageCallback on_message = {}, double deadline_s = 0.0);
  ~SynthesisJob();  // cancels and joins a call still running
  SynthesisJob(const SynthesisJob&) = delete;
  SynthesisJob& operator=(const SynthesisJob&) = delete;

  void cancel() { control_.cancel(); }
  bool done() const { return done_.load(); }
  grpc::Status wait();  // joins; the call's status
  const std::string& field() const { return field_; }  // valid after wait()

 private:
  CallControl control_;
  grpc::Status status_;
  std::string field_;
  std::atomic<bool> done_{false};
  std::thread thread_;
};

// gRPC status code name as in the proto / Python client, e.g. "INVALID_ARGUMENT".
const char* status_code_name(grpc::StatusCode code);

}  // namespace dmg
