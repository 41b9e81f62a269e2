#include "dmg/client.h"

#include <chrono>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <stdexcept>

namespace dmg {
namespace {

std::string read_file(const std::string& path, const std::string& what) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream text;
  if (in) text << in.rdbuf();
  if (!in || in.bad()) throw std::runtime_error("cannot read the " + what + " " + path);
  return text.str();
}

std::string trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t\r\n");
  if (b == std::string::npos) return "";
  return s.substr(b, s.find_last_not_of(" \t\r\n") - b + 1);
}

std::shared_ptr<grpc::ChannelCredentials> credentials(const ConnectionOptions& o) {
  if (!o.client_cert_file.empty() != !o.client_key_file.empty()) {
    throw std::runtime_error("give both a client certificate and its key (mTLS), or neither");
  }
  const bool tls = o.tls || !o.tls_ca_file.empty() || !o.client_cert_file.empty();
  if (!tls) return grpc::InsecureChannelCredentials();
  grpc::SslCredentialsOptions ssl;
  if (!o.tls_ca_file.empty()) ssl.pem_root_certs = read_file(o.tls_ca_file, "CA file");
  if (!o.client_cert_file.empty()) {
    ssl.pem_cert_chain = read_file(o.client_cert_file, "client certificate");
    ssl.pem_private_key = read_file(o.client_key_file, "client key");
  }
  return grpc::SslCredentials(ssl);
}

}  // namespace

std::string load_token(const std::string& token_file) {
  if (!token_file.empty()) {
    std::istringstream text(read_file(token_file, "token file"));
    std::string line;
    while (std::getline(text, line)) {
      line = trim(line);
      if (!line.empty()) return line;
    }
    throw std::runtime_error("the token file " + token_file + " is empty");
  }
  const char* env = std::getenv(kTokenEnv);
  return env ? trim(env) : "";
}

void CallControl::cancel() {
  std::lock_guard<std::mutex> lock(mutex_);
  cancelled_ = true;
  if (context_ != nullptr) context_->TryCancel();
}

bool CallControl::cancelled() const {
  std::lock_guard<std::mutex> lock(mutex_);
  return cancelled_;
}

void CallControl::attach(grpc::ClientContext* context) {
  std::lock_guard<std::mutex> lock(mutex_);
  context_ = context;
  if (cancelled_) context->TryCancel();  // cancelled before the call started
}

void CallControl::detach() {
  std::lock_guard<std::mutex> lock(mutex_);
  context_ = nullptr;
}

Client::Client(const ConnectionOptions& options) : token_(options.token) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(kMaxMessageBytes);
  args.SetMaxSendMessageSize(kMaxMessageBytes);
  if (!options.tls_server_name.empty()) args.SetSslTargetNameOverride(options.tls_server_name);
  channel_ = grpc::CreateCustomChannel(options.target, credentials(options), args);
  stub_ = v1::DmgService::NewStub(channel_);
}

void Client::prepare(grpc::ClientContext& context, double deadline_s) const {
  if (deadline_s > 0.0) {
    context.set_deadline(std::chrono::system_clock::now() +
                         std::chrono::microseconds(int64_t(deadline_s * 1e6)));
  }
  if (!token_.empty()) context.AddMetadata("authorization", "Bearer " + token_);
}

grpc::Status Client::synthesize(const v1::SynthesizeRequest& request, FrameBuffer& buffer,
                                const MessageCallback& on_message, CallControl* control,
                                double deadline_s, std::string* field) {
  buffer.reset(request.keyframes_size() > 0 ? request.keyframes(0).time_s() : 0.0);
  grpc::ClientContext context;
  prepare(context, deadline_s);
  if (control != nullptr) control->attach(&context);
  auto reader = stub_->Synthesize(&context, request);
  v1::SynthesizeResponse msg;
  grpc::Status bad_stream;
  while (reader->Read(&msg)) {
    try {
      if (msg.has_header()) buffer.set_header(msg.header());
      if (msg.has_pair()) buffer.add_pair(msg.pair());
    } catch (const std::invalid_argument& e) {
      // A malformed message: stop the call (the server stops its work) and report it.
      bad_stream = grpc::Status(grpc::StatusCode::INTERNAL, std::string("bad stream: ") + e.what());
      context.TryCancel();
      break;
    }
    if (on_message) on_message(msg);
  }
  grpc::Status status = reader->Finish();
  if (control != nullptr) control->detach();
  buffer.finish();
  if (!bad_stream.ok()) status = bad_stream;
  if (field != nullptr) {
    field->clear();
    const auto& trailers = context.GetServerTrailingMetadata();
    auto it = trailers.find(kFieldMetadataKey);
    if (it != trailers.end()) field->assign(it->second.data(), it->second.size());
  }
  return status;
}

grpc::Status Client::describe(v1::DescribeDatabaseResponse& out, bool omit_clips,
                              double deadline_s) {
  grpc::ClientContext context;
  prepare(context, deadline_s);
  v1::DescribeDatabaseRequest req;
  req.set_omit_clips(omit_clips);
  return stub_->DescribeDatabase(&context, req, &out);
}

SynthesisJob::SynthesisJob(Client& client, v1::SynthesizeRequest request, FrameBuffer& buffer,
                           MessageCallback on_message, double deadline_s) {
  thread_ = std::thread([this, &client, &buffer, request = std::move(request),
                         on_message = std::move(on_message), deadline_s] {
    status_ = client.synthesize(request, buffer, on_message, &control_, deadline_s, &field_);
    done_.store(true);
  });
}

SynthesisJob::~SynthesisJob() {
  if (thread_.joinable()) {
    control_.cancel();
    thread_.join();
  }
}

grpc::Status SynthesisJob::wait() {
  if (thread_.joinable()) thread_.join();
  return status_;
}

const char* status_code_name(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    default: return "UNKNOWN";
  }
}

}  // namespace dmg
