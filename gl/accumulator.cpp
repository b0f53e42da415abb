#include "gl/accumulator.h"

#include <algorithm>

#include "core/error.h"

namespace drrlab::gl {

namespace {

// Worst-case channel bounds (every code 255), image by image: returns the images accumulated before
// the first carry and between later ones.
void derive_limits(BitScheme& s) {
  const Rgb8 top = s.split(255);
  auto fits = [&](int g, int b) { return g + top.g <= 255 && b + top.b <= 255; };
  int g = 0, b = 0, n = 0;
  while (fits(g, b)) g += top.g, b += top.b, ++n;
  s.first_carry_after = n;
  // After any carry G holds at most its kept bits plus B's carry and B its kept bits, whatever came
  // before: a bound valid for every later cycle, so the interval is constant.
  const int mask_G = (1 << s.keep_G) - 1, mask_B = (1 << s.keep_B) - 1;
  g = std::min(255, mask_G + (255 >> s.keep_B));
  b = mask_B;
  n = 0;
  while (fits(g, b)) g += top.g, b += top.b, ++n;
  s.carry_every = n;
  DRRLAB_CHECK(s.first_carry_after > 0 && s.carry_every > 0, "bit scheme " + s.name + " cannot accumulate");
}

}  // namespace

Rgb8 BitScheme::split(uint8_t code) const {
  Rgb8 c;
  c.b = static_cast<uint8_t>(code & ((1 << in_bits[2]) - 1));
  c.g = static_cast<uint8_t>((code >> in_bits[2]) & ((1 << in_bits[1]) - 1));
  c.r = static_cast<uint8_t>(code >> (in_bits[2] + in_bits[1]));
  return c;
}

bool BitScheme::carry_before(int64_t index) const {
  if (index < first_carry_after) return false;
  return (index - first_carry_after) % carry_every == 0;
}

int64_t BitScheme::carries_for(int64_t images) const {
  if (images <= first_carry_after) return 0;
  return 1 + (images - 1 - first_carry_after) / carry_every;
}

BitScheme make_bit_scheme(const std::string& name, std::array<int, 3> in_bits, int keep_G, int keep_B) {
  DRRLAB_CHECK(in_bits[0] + in_bits[1] + in_bits[2] == 8 && keep_B == in_bits[2] &&
                   (in_bits[0] == 0 || keep_G == in_bits[1]) && keep_G >= in_bits[1] && keep_G + keep_B <= 16,
               "inconsistent bit scheme " + name);
  BitScheme s;
  s.name = name;
  s.in_bits = in_bits;
  s.keep_G = keep_G;
  s.keep_B = keep_B;
  derive_limits(s);
  return s;
}

const BitScheme& bit_scheme(const std::string& name) {
  static const std::vector<BitScheme> schemes = {make_bit_scheme("0-4-4", {0, 4, 4}, 4, 4),
                                                 make_bit_scheme("2-3-3", {2, 3, 3}, 3, 3),
                                                 make_bit_scheme("0-3-5", {0, 3, 5}, 7, 5)};
  for (const auto& s : schemes)
    if (s.name == name) return s;
  throw Error("unknown accumulator bit scheme \"" + name + "\" (known: 0-4-4, 2-3-3, 0-3-5)");
}

const std::vector<std::string>& bit_scheme_names() {
  static const std::vector<std::string> names = {"0-4-4", "2-3-3", "0-3-5"};
  return names;
}

void AccumulatorModel::add(uint8_t code) {
  const Rgb8 in = scheme_.split(code);
  auto sat_add = [&](uint8_t& dst, int src) {
    const int sum = dst + src;
    if (sum > 255) ++saturations_;
    dst = static_cast<uint8_t>(std::min(sum, 255));
  };
  sat_add(state_.r, in.r);
  sat_add(state_.g, in.g);
  sat_add(state_.b, in.b);
}

void AccumulatorModel::carry() {
  const Rgb8 s = state_;  // the snapshot both passes read (glCopyTexSubImage2D)
  const int mask_G = (1 << scheme_.keep_G) - 1, mask_B = (1 << scheme_.keep_B) - 1;
  const int r = s.r + (s.g >> scheme_.keep_G);
  const int g = (s.g & mask_G) + (s.b >> scheme_.keep_B);
  if (r > 255) ++saturations_;
  if (g > 255) ++saturations_;
  state_.r = static_cast<uint8_t>(std::min(r, 255));
  state_.g = static_cast<uint8_t>(std::min(g, 255));
  state_.b = static_cast<uint8_t>(s.b & mask_B);
}

void AccumulatorModel::accumulate(const std::vector<uint8_t>& codes, int every_override) {
  for (size_t i = 0; i < codes.size(); ++i) {
    const int64_t n = static_cast<int64_t>(i);
    const bool carry = every_override > 0 ? (n > 0 && n % every_override == 0) : scheme_.carry_before(n);
    if (carry) this->carry();
    add(codes[i]);
  }
}

}  // namespace drrlab::gl
