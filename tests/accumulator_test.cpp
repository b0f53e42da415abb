// Tests of the CPU bit-exact model of the seed's channel-distributed 8-bit accumulator
// (gl/accumulator.h, seed ch. 5): the carry limits derived from the bit assignments match the seed's
// counts, sums are exact up to each scheme's capacity with its carry schedule, and a carry skipped at
// the limit or a sum past the capacity gives the saturated state the model predicts. The GL
// framebuffer is checked against this model bit for bit in tests/gl_test.cpp.
#include "gl/accumulator.h"

#include <gtest/gtest.h>

#include <numeric>
#include <random>

#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab::gl {
namespace {

uint64_t sum_of(const std::vector<uint8_t>& codes) {
  return std::accumulate(codes.begin(), codes.end(), uint64_t{0});
}

TEST(BitScheme, CarryLimitsMatchTheSeed) {
  // Seed 5.1.1: 0-4-4 takes 17 images before the first carry and 15 after each; 2-3-3 36 before the
  // first; 0-3-5 8 before the first and 7 after each, and gives 20 bits.
  const BitScheme& a = bit_scheme("0-4-4");
  EXPECT_EQ(a.first_carry_after, 17);
  EXPECT_EQ(a.carry_every, 15);
  EXPECT_EQ(a.capacity(), 65535u);
  EXPECT_EQ(a.weight_R(), 256u);
  EXPECT_EQ(a.weight_G(), 16u);
  const BitScheme& b = bit_scheme("2-3-3");
  EXPECT_EQ(b.first_carry_after, 36);
  EXPECT_EQ(b.carry_every, 31);
  EXPECT_EQ(b.capacity_bits(), 14);
  const BitScheme& c = bit_scheme("0-3-5");
  EXPECT_EQ(c.first_carry_after, 8);
  EXPECT_EQ(c.carry_every, 7);
  EXPECT_EQ(c.capacity_bits(), 20);
  EXPECT_EQ(c.weight_R(), 4096u);
  // The schedule: carries before images 17, 32, 47, ... (0-based) for 0-4-4.
  EXPECT_FALSE(a.carry_before(16));
  EXPECT_TRUE(a.carry_before(17));
  EXPECT_FALSE(a.carry_before(18));
  EXPECT_TRUE(a.carry_before(32));
  EXPECT_EQ(a.carries_for(17), 0);
  EXPECT_EQ(a.carries_for(18), 1);
  EXPECT_EQ(a.carries_for(32), 1);
  EXPECT_EQ(a.carries_for(33), 2);
}

TEST(BitScheme, SplitAndRecoverAreInverse) {
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    for (int code = 0; code < 256; ++code) {
      const Rgb8 c = s.split(static_cast<uint8_t>(code));
      EXPECT_EQ(s.recover(c), static_cast<uint64_t>(code)) << name << " code " << code;
      EXPECT_LT(c.b, 1 << s.in_bits[2]);
      EXPECT_LT(c.g, 1 << s.in_bits[1]);
    }
  }
  test::expect_error([] { bit_scheme("4-4-0"); }, {"unknown accumulator bit scheme", "0-4-4"});
  EXPECT_THROW(make_bit_scheme("bad", {1, 3, 3}, 3, 3), Error);  // 7 bits
}

TEST(AccumulatorModel, WorstCaseSumsAreExactUpToCapacity) {
  // Stiff case: every image at the top code 255, as many as the capacity holds, with the scheme's
  // carries: no channel may overflow between carries.
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    const size_t n = static_cast<size_t>(s.capacity() / 255);
    const std::vector<uint8_t> codes(n, 255);
    AccumulatorModel m(s);
    m.accumulate(codes);
    EXPECT_EQ(m.recover(), sum_of(codes)) << name;
    EXPECT_EQ(m.saturations(), 0) << name;
    // Well past the capacity R saturates and the sum is short (G and B may still hold more than
    // the capacity's low bits: only R loses bits).
    AccumulatorModel over(s);
    std::vector<uint8_t> more(n + n / 10 + 40, 255);
    over.accumulate(more);
    EXPECT_GT(over.saturations(), 0) << name;
    EXPECT_LT(over.recover(), sum_of(more)) << name;
    EXPECT_EQ(over.state().r, 255) << name;
  }
}

TEST(AccumulatorModel, RandomSequencesAreExact) {
  std::mt19937_64 rng(12);
  for (const auto& name : bit_scheme_names()) {
    const BitScheme& s = bit_scheme(name);
    for (int trial = 0; trial < 200; ++trial) {
      std::uniform_int_distribution<int> len(1, static_cast<int>(s.capacity() / 255));
      std::uniform_int_distribution<int> code(0, 255);
      std::vector<uint8_t> codes(static_cast<size_t>(len(rng)));
      for (auto& c : codes) c = static_cast<uint8_t>(code(rng));
      AccumulatorModel m(s);
      m.accumulate(codes);
      ASSERT_EQ(m.recover(), sum_of(codes)) << name << " trial " << trial;
      ASSERT_EQ(m.saturations(), 0);
    }
  }
}

TEST(AccumulatorModel, SkippedCarryAtTheLimitGivesThePredictedWrongSum) {
  // 0-4-4: 18 images of 255 need the carry before the 18th. Without it G and B saturate at 255:
  // the model predicts 16 * 255 + 255 = 4335 instead of 18 * 255 = 4590.
  const BitScheme& s = bit_scheme("0-4-4");
  const std::vector<uint8_t> codes(18, 255);
  AccumulatorModel carried(s), skipped(s);
  carried.accumulate(codes);
  skipped.accumulate(codes, 1000);  // never carries within 18 images
  EXPECT_EQ(carried.recover(), 4590u);
  EXPECT_EQ(skipped.state(), (Rgb8{0, 255, 255}));
  EXPECT_EQ(skipped.recover(), 16u * 255u + 255u);
  EXPECT_EQ(skipped.saturations(), 2);
  // One image fewer (the limit itself) is exact without a carry.
  AccumulatorModel at_limit(s);
  at_limit.accumulate(std::vector<uint8_t>(17, 255), 1000);
  EXPECT_EQ(at_limit.recover(), 17u * 255u);
  EXPECT_EQ(at_limit.saturations(), 0);
}

TEST(AccumulatorModel, CarryMovesTheHighBitsOneChannelUp) {
  const BitScheme& s = bit_scheme("0-4-4");
  AccumulatorModel m(s);
  for (int i = 0; i < 17; ++i) m.add(0xff);  // G = B = 255
  m.carry();
  // R += 255 >> 4, G = (255 & 15) + (255 >> 4), B = 255 & 15 (seed fig. 5.2).
  EXPECT_EQ(m.state(), (Rgb8{15, 30, 15}));
  EXPECT_EQ(m.recover(), 17u * 255u);
}

}  // namespace
}  // namespace drrlab::gl
