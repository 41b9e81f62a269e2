// A thread-safe buffer of the frames a Synthesize stream delivers, for an engine's animation
// thread to sample while the network thread fills it.
//
// Conventions (those of dmg.v1): rotations are local joint rotations, unit quaternions stored
// w-first (w, x, y, z), `J` per frame; the root position is the motion root's translation in
// metres, Y up. Frame i of the output timeline is at time `start_time_s + i / fps` seconds, on
// the keys' own clock (frame 0 is the first key).
#pragma once

#include <array>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <mutex>
#include <shared_mutex>
#include <string>
#include <vector>

#include "dmg/v1/dmg.pb.h"

namespace dmg {

// One pose: `local_rotations` (J*4 floats, w-first, joint-major) and `root_position` (metres).
struct Pose {
  std::vector<float> local_rotations;
  std::array<float, 3> root_position{0.0f, 0.0f, 0.0f};
};

class FrameBuffer {
 public:
  // Writer side (the client's call thread). `reset` empties the buffer for a new call whose
  // first key is at `start_time_s`; `set_header` takes the stream's header; `add_pair` copies a
  // pair's frames in. Pairs may arrive in any order: frames become available as the prefix of
  // the timeline from frame 0 grows. `add_pair` throws std::invalid_argument on a pair whose
  // arrays do not have the header's shape.
  void reset(double start_time_s);
  void set_header(const v1::SynthesisHeader& header);
  void add_pair(const v1::PairResult& pair);
  void finish();  // the stream ended (successfully or not): no more frames will come

  // Reader side (any thread; every call takes a shared lock and copies out).
  bool has_header() const;
  bool finished() const;
  double fps() const;
  double start_time_s() const;
  int joint_count() const;
  int pair_count() const;        // pairs the header announced
  int pairs_received() const;
  // Blocks until `n` pairs arrived or the stream ended, at most `timeout`; true if `n` arrived.
  bool wait_for_pairs(int n, std::chrono::milliseconds timeout) const;
  std::vector<std::string> joint_names() const;
  // Frames 0 .. frames_available()-1 are final and contiguous.
  int64_t frames_available() const;
  // Time of frame `i`, seconds (keys' clock).
  double frame_time_s(int64_t i) const;
  // Frame `i` exactly as streamed; false if it is not available yet. Reuses `out`'s storage.
  bool frame(int64_t i, Pose& out) const;
  // The pose at time `t_s` (keys' clock): rotations slerped and the root lerped between the
  // two frames around it, clamped to the frames available so far (a frame time gives that
  // frame exactly). False when no frame is available yet.
  bool sample(double t_s, Pose& out) const;
  // Every available frame: rotations (F, J, 4) and root positions (F, 3), row-major.
  void copy_frames(std::vector<float>& local_rotations, std::vector<float>& root_positions) const;

 private:
  void absorb_pending_locked();

  mutable std::shared_mutex mutex_;
  mutable std::condition_variable_any arrived_;  // a pair came in or the stream ended
  bool has_header_ = false;
  bool finished_ = false;
  double start_time_s_ = 0.0;
  double fps_ = 0.0;
  int joint_count_ = 0;
  int pair_count_ = 0;
  int pairs_received_ = 0;
  std::vector<std::string> joint_names_;
  std::vector<float> rotations_;  // (frames_, J, 4)
  std::vector<float> roots_;      // (frames_, 3)
  int64_t frames_ = 0;
  // Pairs that arrived before the frames preceding them, keyed by start frame.
  std::map<int64_t, std::pair<std::vector<float>, std::vector<float>>> pending_;
};

}  // namespace dmg
