// drrlab: the seed's channel-distributed 8-bit accumulator (LaRose 2001, ch. 5), as a CPU
// bit-exact model. The GL renderer (gl/gl_renderer.h) runs the same adds, carries and recovery on
// an RGBA8 framebuffer; tests check the two agree bit for bit.
//
// Representation (seed 5.1.1)
//   An 8-bit input code I (0..255) is split over the Red, Green and Blue channels of an 8-bit
//   unorm framebuffer: B gets the low in_bits[B] bits of I, G the next in_bits[G] bits, R the
//   rest (shifted down so each lands in its channel's low bits). Images are summed by additive
//   blending, which saturates each channel at 255 (0xff/0xff).
//   A carry (seed 5.2.3) keeps the low keep_G bits of G and the low keep_B bits of B and moves
//   the rest one channel up, all from one snapshot of the framebuffer:
//       R' = min(255, R + (G >> keep_G))
//       G' = min(255, (G & (2^keep_G - 1)) + (B >> keep_B))
//       B' = B & (2^keep_B - 1)
//   Recovery (seed 5.1.2): x = w_R R + w_G G + w_B B with w_B = 1, w_G = 2^keep_B and
//   w_R = 2^(keep_B + keep_G); without saturation x is the exact sum of the codes, carried or not.
//
// The schemes (seed fig. 5.1-5.3; the names list the input bits of R-G-B)
//   "0-4-4"  in (0, 4, 4), keep (4, 4): w = (256, 16, 1), 16 bits. 17 images before the first
//            carry, then one every 15 (seed: "17 images", "another 15").
//   "2-3-3"  in (2, 3, 3), keep (3, 3): w = (64, 8, 1), 14 bits. 36 images before the first carry
//            (seed), then one every 31.
//   "0-3-5"  in (0, 3, 5), keep (7, 5): w = (4096, 32, 1), 20 bits. 8 images before the first
//            carry, then one every 7 (seed). G keeps 7 bits: its input is 3 bits, so after a carry
//            G <= 127 + 7 and 8 more images add at most 56, and R carries 2^12 units: the seed's
//            "20 bits" (8 + 7 + 5).
//   The carry limits are derived, not tabulated: the worst-case bound of each channel (every code
//   255) is tracked image by image and a carry runs before the image that could overflow G or B.
//   The capacity (largest exact sum) is 2^(keep_B + keep_G + 8) - 1; beyond it R saturates.
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace drrlab::gl {

struct Rgb8 {
  uint8_t r = 0, g = 0, b = 0;
  bool operator==(const Rgb8&) const = default;
};

struct BitScheme {
  std::string name;
  std::array<int, 3> in_bits{0, 4, 4};  // bits of the input code sent to R, G, B (sum 8)
  int keep_G = 4, keep_B = 4;           // bits each channel keeps at a carry
  int first_carry_after = 0;            // images accumulated before the first carry
  int carry_every = 0;                  // images between later carries

  uint64_t weight_R() const { return uint64_t{1} << (keep_B + keep_G); }
  uint64_t weight_G() const { return uint64_t{1} << keep_B; }
  uint64_t capacity() const { return (uint64_t{1} << (keep_B + keep_G + 8)) - 1; }
  int capacity_bits() const { return keep_B + keep_G + 8; }
  // The channel bytes of one input code.
  Rgb8 split(uint8_t code) const;
  // x = w_R R + w_G G + w_B B.
  uint64_t recover(Rgb8 c) const { return weight_R() * c.r + weight_G() * c.g + c.b; }
  // True when a carry runs before image `index` (0-based) of a stack: after images N1, N1 + N2, ...
  bool carry_before(int64_t index) const;
  // Carries a stack of `images` images needs.
  int64_t carries_for(int64_t images) const;
};

// "0-4-4", "2-3-3" or "0-3-5"; throws drrlab::Error otherwise.
const BitScheme& bit_scheme(const std::string& name);
const std::vector<std::string>& bit_scheme_names();
// A scheme from its bits (for tests of the derivation): in_bits sum to 8, keep_B == in_bits[2],
// keep_G == in_bits[1] when in_bits[0] > 0.
BitScheme make_bit_scheme(const std::string& name, std::array<int, 3> in_bits, int keep_G, int keep_B);

// The framebuffer pixel of the seed's emulated accumulator, operation by operation.
class AccumulatorModel {
 public:
  explicit AccumulatorModel(const BitScheme& scheme) : scheme_(scheme) {}
  // Additive blend of split(code), each channel saturating at 255.
  void add(uint8_t code);
  // The carry of the header comment.
  void carry();
  // Adds codes[0..n) with the scheme's carry schedule (carry_before), or carrying every
  // `every_override` images when that is > 0 (a test forcing a late carry).
  void accumulate(const std::vector<uint8_t>& codes, int every_override = 0);
  Rgb8 state() const { return state_; }
  uint64_t recover() const { return scheme_.recover(state_); }
  // Channel adds (or carry adds) that hit 255 and lost bits.
  int64_t saturations() const { return saturations_; }

 private:
  const BitScheme& scheme_;
  Rgb8 state_;
  int64_t saturations_ = 0;
};

}  // namespace drrlab::gl
