#include "dmg/keys.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <sstream>
#include <vector>

#include <nlohmann/json.hpp>

namespace dmg {
namespace {

using nlohmann::json;

// The keys each level of a keys file may hold (dmg/synthesis/keys.py).
const std::vector<std::string> kTopKeys = {"keyframes", "options"};
const std::vector<std::string> kOptionKeys = {"k", "b", "max_iterations", "seed", "labels",
                                              "exclude_clips"};
const std::vector<std::string> kKeyframeKeys = {"time_s", "clip", "frame", "pose", "placement"};
const std::vector<std::string> kPlacementKeys = {"x_m", "z_m", "heading_deg", "heading_rad"};
const std::vector<std::string> kPoseKeys = {"root_position_m", "local_rotations_wxyz"};

size_t edit_distance(const std::string& a, const std::string& b) {
  std::vector<size_t> row(b.size() + 1);
  for (size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    size_t diag = row[0];
    row[0] = i;
    for (size_t j = 1; j <= b.size(); ++j) {
      const size_t up = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diag + (a[i - 1] == b[j - 1] ? 0 : 1)});
      diag = up;
    }
  }
  return row[b.size()];
}

std::string join(const std::vector<std::string>& v) {
  std::string out;
  for (const auto& s : v) out += (out.empty() ? "" : ", ") + s;
  return out;
}

std::string at(const std::string& where, const std::string& key) {
  return where.empty() ? key : where + "." + key;
}

// Refuse a key not in `valid`, suggesting the nearest valid one (a typo such as
// `max_iteration` would otherwise be silently ignored).
void check_keys(const json& d, const std::vector<std::string>& valid, const std::string& where) {
  for (const auto& item : d.items()) {
    const std::string& key = item.key();
    if (std::find(valid.begin(), valid.end(), key) != valid.end()) continue;
    std::string near;
    size_t best = std::string::npos;
    for (const auto& v : valid) {
      const size_t d2 = edit_distance(key, v);
      if (d2 < best) best = d2, near = v;
    }
    const std::string hint = best <= std::max<size_t>(2, key.size() / 3)
                                 ? "did you mean '" + near + "'?"
                                 : "valid keys: " + join(valid);
    throw KeysError(at(where, key), "unknown key '" + key + "' (" + hint + ")");
  }
}

const json& object(const json& v, const std::string& where) {
  if (!v.is_object()) throw KeysError(where, "must be an object, got " + std::string(v.type_name()));
  return v;
}

double number(const json& d, const std::string& key, const std::string& where) {
  auto it = d.find(key);
  if (it == d.end() || !it->is_number()) throw KeysError(at(where, key), "missing or not a number");
  return it->get<double>();
}

bool integer(const json& d, const std::string& key, const std::string& where, int64_t& out) {
  auto it = d.find(key);
  if (it == d.end()) return false;
  if (!it->is_number_integer()) {
    throw KeysError(at(where, key), "must be an integer, got " + it->dump());
  }
  out = it->get<int64_t>();
  return true;
}

std::string show(const json& v, size_t limit = 40) {
  const std::string text = v.dump();
  return text.size() <= limit ? text : text.substr(0, limit - 3) + "...";
}

bool numbers(const json& v, size_t n) {
  return v.is_array() && v.size() == n &&
         std::all_of(v.begin(), v.end(), [](const json& x) { return x.is_number(); });
}

void placement(const json& d, const std::string& where, v1::Placement* out) {
  check_keys(d, kPlacementKeys, where);
  if (d.contains("heading_deg") && d.contains("heading_rad")) {
    throw KeysError(where + ".heading_rad", "give heading_deg or heading_rad, not both");
  }
  double heading = 0.0;
  if (d.contains("heading_deg")) {
    heading = number(d, "heading_deg", where) * (M_PI / 180.0);  // as numpy's radians()
  } else if (d.contains("heading_rad")) {
    heading = number(d, "heading_rad", where);
  }
  out->set_x_m(number(d, "x_m", where));
  out->set_z_m(number(d, "z_m", where));
  out->set_heading_rad(heading);
}

void pose(const json& d, const std::string& where, v1::ExplicitPose* out) {
  check_keys(d, kPoseKeys, where);
  for (const auto& key : kPoseKeys) {
    if (!d.contains(key)) throw KeysError(where + "." + key, "missing");
  }
  const json& root = d["root_position_m"];
  const json& lrot = d["local_rotations_wxyz"];
  if (!numbers(root, 3)) {
    throw KeysError(where + ".root_position_m",
                    "must be [x, y, z]: 3 numbers, metres, Y-up; got " + show(root));
  }
  if (!lrot.is_array() || lrot.empty()) {
    throw KeysError(where + ".local_rotations_wxyz",
                    "must be a list of J rows [w, x, y, z], one per joint of the database "
                    "skeleton (shape (J, 4)); got " + show(lrot));
  }
  for (const auto& x : root) out->add_root_position(x.get<double>());
  for (size_t j = 0; j < lrot.size(); ++j) {
    if (!numbers(lrot[j], 4)) {
      throw KeysError(where + ".local_rotations_wxyz[" + std::to_string(j) + "]",
                      "must be [w, x, y, z]: 4 numbers (a unit quaternion, w first); got " +
                          show(lrot[j]) + " (the whole array has shape (J, 4), one row per joint)");
    }
    // float32 on the wire, rounded from the file's double as the Python client does.
    for (const auto& x : lrot[j]) out->add_local_rotations(static_cast<float>(x.get<double>()));
  }
}

void keyframe(const json& kv, const std::string& where, v1::Keyframe* out) {
  const json& k = object(kv, where);
  check_keys(k, kKeyframeKeys, where);
  out->set_time_s(number(k, "time_s", where));
  if (k.contains("placement")) {
    placement(object(k["placement"], where + ".placement"), where + ".placement",
              out->mutable_placement());
  }
  const bool has_pose = k.contains("pose");
  if (has_pose) pose(object(k["pose"], where + ".pose"), where + ".pose", out->mutable_explicit_pose());
  if (k.contains("clip") || k.contains("frame")) {
    if (!k.contains("clip") || !k["clip"].is_string()) {
      throw KeysError(where + ".clip", "give 'clip' (string) and 'frame', or 'pose'");
    }
    if (!k.contains("frame") || !k["frame"].is_number_integer()) {
      throw KeysError(where + ".frame", "give 'clip' and 'frame' (integer), or 'pose'");
    }
    if (has_pose) throw KeysError(where, "give either a database frame (clip + frame) or a pose");
    out->mutable_frame_ref()->set_clip(k["clip"].get<std::string>());
    out->mutable_frame_ref()->set_frame(k["frame"].get<int64_t>());
  } else if (!has_pose) {
    throw KeysError(where, "give 'clip' (string) and 'frame' (integer), or 'pose'");
  }
}

std::string text_of(const json& v) { return v.is_string() ? v.get<std::string>() : v.dump(); }

void options(const json& o, v1::SynthesisOptions* out) {
  check_keys(o, kOptionKeys, "options");
  int64_t v = 0;
  if (integer(o, "k", "options", v)) out->set_k(int32_t(std::clamp<int64_t>(v, INT32_MIN, INT32_MAX)));
  if (integer(o, "b", "options", v)) out->set_b(int32_t(std::clamp<int64_t>(v, INT32_MIN, INT32_MAX)));
  if (integer(o, "max_iterations", "options", v)) {
    out->set_max_iterations(int32_t(std::clamp<int64_t>(v, INT32_MIN, INT32_MAX)));
  }
  if (integer(o, "seed", "options", v)) out->set_seed(v);
  if (o.contains("labels") && !o["labels"].is_null()) {
    for (const auto& item : object(o["labels"], "options.labels").items()) {
      if (!item.value().is_array()) {
        throw KeysError("options.labels[" + item.key() + "]", "must be a list of label values");
      }
      auto* values = (*out->mutable_labels())[item.key()].mutable_values();
      for (const auto& x : item.value()) values->Add(text_of(x));
    }
  }
  if (o.contains("exclude_clips")) {
    if (!o["exclude_clips"].is_array()) {
      throw KeysError("options.exclude_clips", "must be a list of clip names");
    }
    for (const auto& x : o["exclude_clips"]) out->add_exclude_clips(text_of(x));
  }
}

}  // namespace

v1::SynthesizeRequest request_from_keys_json(const std::string& text) {
  json data;
  try {
    data = json::parse(text);
  } catch (const json::parse_error& e) {
    throw KeysError("keys", std::string("invalid JSON: ") + e.what());
  }
  if (!data.is_object() || !data.contains("keyframes") || !data["keyframes"].is_array()) {
    throw KeysError("keyframes", "the keys file must be an object with a 'keyframes' list");
  }
  check_keys(data, kTopKeys, "");
  v1::SynthesizeRequest req;
  const json& keys = data["keyframes"];
  for (size_t i = 0; i < keys.size(); ++i) {
    keyframe(keys[i], "keyframes[" + std::to_string(i) + "]", req.add_keyframes());
  }
  if (data.contains("options") && !data["options"].is_null()) {
    options(object(data["options"], "options"), req.mutable_options());
  }
  return req;
}

v1::SynthesizeRequest load_keys(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw KeysError("keys", "cannot read " + path);
  std::ostringstream text;
  text << in.rdbuf();
  if (in.bad()) throw KeysError("keys", "cannot read " + path);
  try {
    return request_from_keys_json(text.str());
  } catch (const KeysError& e) {
    if (e.field() != "keys") throw;
    throw KeysError("keys", path + ": " + std::string(e.what()).substr(6));
  }
}

}  // namespace dmg
