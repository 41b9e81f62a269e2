// Self-check of dmg::FrameBuffer without a server: pairs out of order, exact frames at frame
// times, slerp between frames, clamping, and a reader thread sampling while a writer appends.
// Prints "ok" and exits 0, or names the failed check and exits 1.
#include <atomic>
#include <cmath>
#include <iostream>
#include <thread>

#include "dmg/frame_buffer.h"

namespace {

int failures = 0;
void check(bool ok, const char* what) {
  if (!ok) {
    std::cerr << "FAILED: " << what << std::endl;
    ++failures;
  }
}

// Pair `index` of `frames` frames starting at `start`, J joints: joint j of frame f rotated by
// angle 0.01 * (f + 1) * (j + 1) about +Y, root at (f, 0.9, -f) metres.
dmg::v1::PairResult make_pair(int index, int64_t start, int frames, int joints) {
  dmg::v1::PairResult p;
  p.set_pair_index(index);
  p.set_start_frame(start);
  p.set_frame_count(frames);
  p.set_joint_count(joints);
  for (int64_t f = start; f < start + frames; ++f) {
    for (int j = 0; j < joints; ++j) {
      const double half = 0.005 * double(f + 1) * double(j + 1);
      p.add_local_rotations(float(std::cos(half)));
      p.add_local_rotations(0.0f);
      p.add_local_rotations(float(std::sin(half)));
      p.add_local_rotations(0.0f);
    }
    p.add_root_positions(float(f));
    p.add_root_positions(0.9f);
    p.add_root_positions(float(-f));
  }
  return p;
}

}  // namespace

int main() {
  const int joints = 3, pairs = 40, per_pair = 30;
  dmg::v1::SynthesisHeader header;
  header.set_fps(30.0);
  header.set_pair_count(pairs);
  for (int j = 0; j < joints; ++j) header.mutable_skeleton()->add_joint_names("j" + std::to_string(j));

  dmg::FrameBuffer buffer;
  dmg::Pose pose;
  buffer.reset(2.0);  // first key at 2 s
  check(!buffer.sample(2.0, pose), "no frame before the header");
  buffer.set_header(header);
  // Pair 1 before pair 0: nothing available until pair 0 arrives.
  buffer.add_pair(make_pair(1, per_pair, per_pair, joints));
  check(buffer.frames_available() == 0, "a later pair alone adds no frames");
  buffer.add_pair(make_pair(0, 0, per_pair, joints));
  check(buffer.frames_available() == 2 * per_pair, "pairs 0 and 1 give 60 frames");

  const dmg::v1::PairResult ref = make_pair(0, 0, per_pair, joints);
  check(buffer.sample(buffer.frame_time_s(7), pose), "sample frame 7");
  bool exact = pose.root_position[0] == 7.0f;
  for (int c = 0; c < joints * 4; ++c) exact &= pose.local_rotations[c] == ref.local_rotations(7 * joints * 4 + c);
  check(exact, "a frame time gives that frame bit-exactly");

  buffer.sample(2.0 + 7.5 / 30.0, pose);  // halfway between frames 7 and 8
  const double half = 0.005 * 8.5 * 3.0;  // joint 2: the halfway angle
  check(std::abs(pose.local_rotations[8] - std::cos(half)) < 1e-6 &&
            std::abs(pose.local_rotations[10] - std::sin(half)) < 1e-6,
        "slerp halfway");
  check(std::abs(pose.root_position[0] - 7.5f) < 1e-6, "root lerp halfway");
  buffer.sample(100.0, pose);
  check(pose.root_position[0] == float(2 * per_pair - 1), "clamped to the last available frame");
  buffer.sample(-5.0, pose);
  check(pose.root_position[0] == 0.0f, "clamped to frame 0");

  // A reader samples while a writer appends: it never sees a torn or shrinking buffer.
  std::atomic<bool> stop{false};
  std::atomic<int64_t> bad{0}, reads{0};
  std::thread reader([&] {
    dmg::Pose p;
    int64_t last = 0;
    while (!stop.load()) {
      const int64_t n = buffer.frames_available();
      if (n < last) ++bad;
      last = n;
      if (n > 0 && buffer.sample(buffer.frame_time_s(n - 1), p)) {
        if (p.root_position[0] < float(n - 1) || p.local_rotations.size() != size_t(joints * 4)) ++bad;
        ++reads;
      }
    }
  });
  std::atomic<bool> woke{false};
  std::thread waiter([&] { woke.store(buffer.wait_for_pairs(pairs, std::chrono::seconds(10))); });
  for (int i = 2; i < pairs; ++i) buffer.add_pair(make_pair(i, int64_t(i) * per_pair, per_pair, joints));
  buffer.finish();
  stop.store(true);
  reader.join();
  waiter.join();
  check(woke.load(), "wait_for_pairs wakes when the last pair arrives");
  check(!buffer.wait_for_pairs(pairs + 1, std::chrono::milliseconds(1)), "finished: no wait");
  check(bad.load() == 0, "concurrent reads consistent");
  check(buffer.frames_available() == int64_t(pairs) * per_pair, "all frames available");
  check(buffer.pairs_received() == pairs && buffer.finished(), "pairs counted, finished");

  bool threw = false;
  try {
    auto p = make_pair(99, 0, 2, joints);
    p.mutable_root_positions()->RemoveLast();
    buffer.add_pair(p);
  } catch (const std::invalid_argument&) {
    threw = true;
  }
  check(threw, "a malformed pair is refused");
  if (failures == 0) std::cout << "ok (" << reads.load() << " concurrent reads)" << std::endl;
  return failures == 0 ? 0 : 1;
}
