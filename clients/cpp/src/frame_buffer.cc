#include "dmg/frame_buffer.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace dmg {
namespace {

// Shortest-arc slerp of w-first unit quaternions; a = 0 gives `p`, a = 1 gives `q`.
void slerp(const float* p, const float* q, double a, float* out) {
  double dot = 0.0;
  for (int c = 0; c < 4; ++c) dot += double(p[c]) * double(q[c]);
  const double sign = dot < 0.0 ? -1.0 : 1.0;  // q and -q are one rotation: take the short way
  dot = std::min(1.0, std::abs(dot));
  double wp = 1.0 - a, wq = a;
  if (dot < 0.9995) {  // else nearly equal: lerp, then normalise (avoids sin(theta) ~ 0)
    const double theta = std::acos(dot);
    const double s = std::sin(theta);
    wp = std::sin((1.0 - a) * theta) / s;
    wq = std::sin(a * theta) / s;
  }
  double r[4], norm = 0.0;
  for (int c = 0; c < 4; ++c) {
    r[c] = wp * p[c] + wq * sign * q[c];
    norm += r[c] * r[c];
  }
  norm = std::sqrt(norm);
  for (int c = 0; c < 4; ++c) out[c] = float(r[c] / norm);
}

}  // namespace

void FrameBuffer::reset(double start_time_s) {
  std::unique_lock lock(mutex_);
  has_header_ = finished_ = false;
  start_time_s_ = start_time_s;
  fps_ = 0.0;
  joint_count_ = pair_count_ = pairs_received_ = 0;
  joint_names_.clear();
  rotations_.clear();
  roots_.clear();
  frames_ = 0;
  pending_.clear();
}

void FrameBuffer::set_header(const v1::SynthesisHeader& header) {
  if (!(header.fps() > 0.0)) throw std::invalid_argument("header: fps must be positive");
  std::unique_lock lock(mutex_);
  fps_ = header.fps();
  joint_count_ = header.skeleton().joint_names_size();
  pair_count_ = header.pair_count();
  joint_names_.assign(header.skeleton().joint_names().begin(),
                      header.skeleton().joint_names().end());
  has_header_ = true;
}

void FrameBuffer::add_pair(const v1::PairResult& pair) {
  std::unique_lock lock(mutex_);
  if (!has_header_) throw std::invalid_argument("pair before the header");
  const int64_t f = pair.frame_count(), j = pair.joint_count();
  if (j != joint_count_ || pair.local_rotations_size() != f * j * 4 ||
      pair.root_positions_size() != f * 3 || pair.start_frame() < 0) {
    throw std::invalid_argument(
        "pair " + std::to_string(pair.pair_index()) + ": expected " + std::to_string(f) + "x" +
        std::to_string(joint_count_) + "x4 rotations and " + std::to_string(f) +
        "x3 positions, got " + std::to_string(pair.local_rotations_size()) + " and " +
        std::to_string(pair.root_positions_size()) + " values");
  }
  std::vector<float> rot(pair.local_rotations().begin(), pair.local_rotations().end());
  std::vector<float> pos(pair.root_positions().begin(), pair.root_positions().end());
  pending_[pair.start_frame()] = {std::move(rot), std::move(pos)};
  ++pairs_received_;
  absorb_pending_locked();
  lock.unlock();
  arrived_.notify_all();
}

void FrameBuffer::absorb_pending_locked() {
  for (auto it = pending_.begin(); it != pending_.end() && it->first <= frames_;) {
    if (it->first == frames_) {
      const auto& [rot, pos] = it->second;
      rotations_.insert(rotations_.end(), rot.begin(), rot.end());
      roots_.insert(roots_.end(), pos.begin(), pos.end());
      frames_ += int64_t(pos.size() / 3);
    }
    it = pending_.erase(it);  // absorbed, or overlapping frames already held: dropped
  }
}

void FrameBuffer::finish() {
  {
    std::unique_lock lock(mutex_);
    finished_ = true;
  }
  arrived_.notify_all();
}

bool FrameBuffer::wait_for_pairs(int n, std::chrono::milliseconds timeout) const {
  std::shared_lock lock(mutex_);
  arrived_.wait_for(lock, timeout, [&] { return pairs_received_ >= n || finished_; });
  return pairs_received_ >= n;
}

bool FrameBuffer::has_header() const { std::shared_lock l(mutex_); return has_header_; }
bool FrameBuffer::finished() const { std::shared_lock l(mutex_); return finished_; }
double FrameBuffer::fps() const { std::shared_lock l(mutex_); return fps_; }
double FrameBuffer::start_time_s() const { std::shared_lock l(mutex_); return start_time_s_; }
int FrameBuffer::joint_count() const { std::shared_lock l(mutex_); return joint_count_; }
int FrameBuffer::pair_count() const { std::shared_lock l(mutex_); return pair_count_; }
int FrameBuffer::pairs_received() const { std::shared_lock l(mutex_); return pairs_received_; }
int64_t FrameBuffer::frames_available() const { std::shared_lock l(mutex_); return frames_; }

std::vector<std::string> FrameBuffer::joint_names() const {
  std::shared_lock l(mutex_);
  return joint_names_;
}

double FrameBuffer::frame_time_s(int64_t i) const {
  std::shared_lock l(mutex_);
  return fps_ > 0.0 ? start_time_s_ + double(i) / fps_ : start_time_s_;
}

bool FrameBuffer::frame(int64_t i, Pose& out) const {
  std::shared_lock l(mutex_);
  if (i < 0 || i >= frames_) return false;
  const size_t n = size_t(joint_count_) * 4;
  out.local_rotations.assign(rotations_.begin() + i * n, rotations_.begin() + (i + 1) * n);
  std::copy_n(roots_.begin() + i * 3, 3, out.root_position.begin());
  return true;
}

bool FrameBuffer::sample(double t_s, Pose& out) const {
  std::shared_lock l(mutex_);
  if (frames_ == 0) return false;
  double x = (t_s - start_time_s_) * fps_;
  // A time computed as start + i / fps lands on frame i even after rounding.
  if (std::abs(x - std::round(x)) < 1e-6) x = std::round(x);
  x = std::clamp(x, 0.0, double(frames_ - 1));
  const int64_t i = int64_t(std::floor(x));
  const double a = x - double(i);
  const size_t n = size_t(joint_count_) * 4;
  out.local_rotations.resize(n);
  const float* p = rotations_.data() + i * n;
  if (a == 0.0) {
    std::copy_n(p, n, out.local_rotations.begin());
    std::copy_n(roots_.begin() + i * 3, 3, out.root_position.begin());
    return true;
  }
  const float* q = p + n;
  for (int jj = 0; jj < joint_count_; ++jj) slerp(p + 4 * jj, q + 4 * jj, a, &out.local_rotations[4 * jj]);
  for (int c = 0; c < 3; ++c) {
    out.root_position[c] = float((1.0 - a) * roots_[i * 3 + c] + a * roots_[(i + 1) * 3 + c]);
  }
  return true;
}

void FrameBuffer::copy_frames(std::vector<float>& local_rotations,
                              std::vector<float>& root_positions) const {
  std::shared_lock l(mutex_);
  local_rotations = rotations_;
  root_positions = roots_;
}

}  // namespace dmg
