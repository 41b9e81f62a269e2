// The keys JSON format of `dmg synth --keys KEYS.json` (README "Keys JSON",
// dmg/synthesis/keys.py) read into a dmg.v1.SynthesizeRequest.
//
// Shape checks only, as the Python reader does: types, required keys, no unknown keys (with the
// nearest valid key suggested); what the values mean (ranges, clip names, times) is checked by
// the server, which names the field the same way.
#pragma once

#include <stdexcept>
#include <string>

#include "dmg/v1/dmg.pb.h"

namespace dmg {

// A malformed keys file: `field` is spelt as in the file, e.g. `keyframes[2].placement.x_m`.
class KeysError : public std::runtime_error {
 public:
  KeysError(std::string field, const std::string& message)
      : std::runtime_error(field + ": " + message), field_(std::move(field)) {}
  const std::string& field() const { return field_; }

 private:
  std::string field_;
};

// The request of a keys document (its text). Options left out stay unset (server defaults).
v1::SynthesizeRequest request_from_keys_json(const std::string& text);
// The same, read from a file (KeysError with field `keys` when it cannot be read or parsed).
v1::SynthesizeRequest load_keys(const std::string& path);

}  // namespace dmg
