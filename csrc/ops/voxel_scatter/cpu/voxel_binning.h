// SPDX-License-Identifier: Apache-2.0
// The CPU per-point binning that voxel_scatter (dense grid) and voxel_cells (per-point cell
// offsets) share: optional float64 pose -> float32, float32 crop, float64 floor(p / v), as one
// parallel pass over the points. What happens to a point's cell is the Sink's business, so both ops
// run the same arithmetic, bit for bit, on the scalar and on the AVX2 path.
//
// A Sink has: kShift (cell -> address units: log2 of the element size for a grid of addresses, 0
// for plain offsets); base(t) (int64: where sweep t's cells start, an address or an offset);
// put(row, t, c) for one point (c: its offset within the sweep, or -1 when dropped); drop(row) for
// a point whose sweep_index is out of range; put4(row, at, ok) for 4 consecutive rows (at: base +
// (offset << kShift) per lane, garbage where ok is clear). `row` is the point's index in the
// concatenation of all segments. Each parallel task works on its own copy of the sink.
#pragma once

#include <ATen/Parallel.h>
#include <ATen/Version.h>
#include <ATen/core/Tensor.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <limits>
#include <optional>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

#include "ops/voxel_scatter/voxel_scatter.h"

namespace priormotion::voxel_binning {

// Rows [0, n) of one (n, >=3) float32 tensor: x, y, z of row i at base + i * s0 + {0, 1, 2} * s1.
struct Segment {
  const float* base;
  int64_t n, s0, s1;
  int64_t sweep;  // the sweep of every row in the list form; unused in the indexed form
  int64_t first;  // index of row 0 in the concatenation of all segments
  int64_t cols;   // the tensor's columns (>= 3): whether a 16-byte row load stays inside a row
};

// Everything the per-point loop reads, as plain numbers and pointers.
struct Params {
  float lo32[3], hi32[3];  // crop (exclusive), extents rounded to float32
  double v[3], off[3];     // voxel size; floor(min / v)
  // 1 / v where that is exact (v a power of two): p / v and p * (1 / v) are then the correctly
  // rounded values of the same real number, so equal bit for bit, and the multiply is ~10x cheaper
  // than the division that dominates the pass (x and y of the default grid: v = 0.25).
  double inv[3];
  bool exact_inv[3];
  double dim[3];           // D_i as float64, for the range check on the float64 index
  // Every point inside the crop has its indices in [0, D) (checked at both float32 ends of the
  // crop: p -> floor(fl(p / v)) is monotonic), so the vector path's range check is the crop's.
  bool crop_in_range;
  // x and y can be binned in float32, 8 lanes, bit for bit (bin_rows_avx2_f32xy): see f32_xy_exact.
  bool f32_xy;
  int64_t out_st, out_s[3];
  int64_t num_sweeps;
  const double* tf;  // (T, 3, 4) row-major: R | t of each sweep; nullptr without transforms
  const void* sweep_index;
  int64_t si_stride;
};

struct ListForm {};  // sweep index type tag: the sweep comes from the segment

// NB: an optimisation barrier on a product, so that no compiler fuses it with the following add
// into an FMA (GCC contracts C++ by default wherever the target ISA has FMA, e.g. -march=native);
// the reference rounds every product and sum. Free: the value stays in its register.
inline double rounded(double v) {
#if defined(__GNUC__) && defined(__x86_64__)
  asm("" : "+x"(v));
#elif defined(__GNUC__) && defined(__aarch64__)
  asm("" : "+w"(v));
#endif
  return v;
}

// std::floor for every double, without a libm call (the x86-64 baseline has no roundsd): below
// 2^52 truncation is exact and we correct negatives; at or above 2^52 (and +-Inf) q is integral.
inline double floor_exact(double q) {
  if (!(std::fabs(q) < 4503599627370496.0)) return q;
  const double t = static_cast<double>(static_cast<int64_t>(q));
  return t > q ? t - 1.0 : t;
}

// float64(p) / v along axis a, IEEE-exact (Params::inv).
inline double quotient(const Params& P, int a, float p) {
  return P.exact_inv[a] ? static_cast<double>(p) * P.inv[a] : static_cast<double>(p) / P.v[a];
}

// Offset of one point of sweep t within its sweep's grid, or -1 when it is dropped (outside the
// crop, NaN/Inf, or an index outside [0, D) from rounding, which the default grid never produces).
template <bool kTransform>
inline int64_t cell_of(const Params& P, float x, float y, float z, int64_t t) {
  if constexpr (kTransform) {
    // ((R0 x + R1 y) + R2 z) + t0 in float64, every operation rounded, then rounded to float32.
    const double* m = P.tf + 12 * t;
    const double xd = x, yd = y, zd = z;
    x = static_cast<float>(rounded(m[0] * xd) + rounded(m[1] * yd) + rounded(m[2] * zd) + m[3]);
    y = static_cast<float>(rounded(m[4] * xd) + rounded(m[5] * yd) + rounded(m[6] * zd) + m[7]);
    z = static_cast<float>(rounded(m[8] * xd) + rounded(m[9] * yd) + rounded(m[10] * zd) + m[11]);
  }
  // Strict float32 compares: NaN fails them, and so do +-Inf against finite extents.
  if (!(x > P.lo32[0] && x < P.hi32[0] && y > P.lo32[1] && y < P.hi32[1] && z > P.lo32[2] &&
        z < P.hi32[2]))
    return -1;
  // True float64 division (a reciprocal multiply only where it is exact, Params::inv): bit-exact
  // with floor(p / v) in numpy/torch.
  const double ix = floor_exact(quotient(P, 0, x)) - P.off[0];
  const double iy = floor_exact(quotient(P, 1, y)) - P.off[1];
  const double iz = floor_exact(quotient(P, 2, z)) - P.off[2];
  if (!(ix >= 0 && ix < P.dim[0] && iy >= 0 && iy < P.dim[1] && iz >= 0 && iz < P.dim[2]))
    return -1;
  return static_cast<int64_t>(ix) * P.out_s[0] + static_cast<int64_t>(iy) * P.out_s[1] +
         static_cast<int64_t>(iz) * P.out_s[2];
}

// Whether every float32 point strictly inside the crop (lo32, hi32) gets indices in [0, D) on every
// axis: the first and last float32 inside do, and floor(fl(p / v)) - off is non-decreasing in p
// (v > 0; a correctly rounded quotient or exact product is monotonic). False for an empty crop
// (nothing passes it either way).
// $PRIORMOTION_VB_RANGE_CHECKS=1 (read once) keeps the vector path's index range checks even where
// the crop implies them: no grid we know of needs them (test_voxel_cells runs that path with it).
inline bool force_range_checks() {
  static const bool yes = [] {
    const char* v = std::getenv("PRIORMOTION_VB_RANGE_CHECKS");
    return v != nullptr && std::string(v) == "1";
  }();
  return yes;
}

inline bool crop_implies_range(const Params& P) {
  if (force_range_checks()) return false;
  for (int a = 0; a < 3; ++a) {
    const float first = std::nextafter(P.lo32[a], std::numeric_limits<float>::infinity());
    const float last = std::nextafter(P.hi32[a], -std::numeric_limits<float>::infinity());
    if (!(first <= last) || !std::isfinite(first) || !std::isfinite(last)) return false;
    const double i0 = floor_exact(quotient(P, a, first)) - P.off[a];
    const double i1 = floor_exact(quotient(P, a, last)) - P.off[a];
    if (!(i0 >= 0 && i1 < P.dim[a])) return false;
  }
  return true;
}

// Whether axes x and y (and the cell sums) are exact in float32, so that bin_rows_avx2_f32xy gives
// the float64 path's cells bit for bit: 1 / v a power of two >= 1 on both axes (p * inv is then
// exact in float32 as in float64, subnormal p included, and floor of an exact value is the same
// integer), the crop implying the index ranges, every float32 inside the crop scaled below 2^24,
// floor(p / v) - off exact (|off| + D < 2^24), and every offset of every sweep (num_sweeps x cells)
// at most 2^24, so that the float32 sum ix s_x + iy s_y + iz s_z + t cells is exact too.
inline bool f32_xy_exact(const Params& P) {
  constexpr double kExact = 16777216.0;  // 2^24
  if (!P.crop_in_range) return false;
  for (int a = 0; a < 2; ++a) {
    if (!P.exact_inv[a] || !(P.inv[a] >= 1.0)) return false;
    const double lo = std::fabs(static_cast<double>(P.lo32[a])) * P.inv[a];
    const double hi = std::fabs(static_cast<double>(P.hi32[a])) * P.inv[a];
    if (!(lo < kExact && hi < kExact && std::fabs(P.off[a]) + P.dim[a] < kExact)) return false;
  }
  if (!(std::fabs(P.off[2]) + P.dim[2] < kExact)) return false;
  return static_cast<double>(P.num_sweeps) * static_cast<double>(P.out_st) <= kExact;
}

// The Params of a checked grid; tf and sweep_index are set by the caller.
inline Params params_of(const voxel_scatter_detail::Grid& g) {
  Params P{};
  for (int i = 0; i < 3; ++i) {
    P.lo32[i] = g.lo32[i];
    P.hi32[i] = g.hi32[i];
    P.v[i] = g.v[i];
    int e = 0;
    const double inv = 1.0 / g.v[i];
    P.exact_inv[i] = std::frexp(g.v[i], &e) == 0.5 && std::isfinite(inv) && std::frexp(inv, &e) == 0.5;
    P.inv[i] = P.exact_inv[i] ? inv : 0.0;
    P.off[i] = g.off[i];
    P.dim[i] = static_cast<double>(g.dim[i]);
    P.out_s[i] = g.out_stride[i];
  }
  P.out_st = g.out_stride_t;
  P.num_sweeps = g.num_sweeps;
  P.crop_in_range = crop_implies_range(P);
  P.f32_xy = f32_xy_exact(P);  // (false under PRIORMOTION_VB_RANGE_CHECKS=1: needs crop_in_range)
  return P;
}

// The sweep of row i, or -1 for an out-of-range sweep_index (defined: such points are dropped).
template <typename SI>
inline int64_t sweep_of(const Params& P, const Segment& s, int64_t i) {
  if constexpr (std::is_same_v<SI, ListForm>) {
    return s.sweep;
  } else {
    const auto t = static_cast<int64_t>(static_cast<const SI*>(P.sweep_index)[i * P.si_stride]);
    return t >= 0 && t < P.num_sweeps ? t : -1;
  }
}

// Rows [lo, hi) of segment s, one point at a time (any ISA; also the tail of the AVX2 loop).
template <typename SI, bool kTransform, typename Sink>
void bin_rows(const Params& P, const Segment& s, int64_t lo, int64_t hi, Sink& sink) {
  for (int64_t i = lo; i < hi; ++i) {
    const int64_t t = sweep_of<SI>(P, s, i);
    if (t < 0) {
      sink.drop(s.first + i);
      continue;
    }
    const float* r = s.base + i * s.s0;
    sink.put(s.first + i, t, cell_of<kTransform>(P, r[0], r[s.s1], r[2 * s.s1], t));
  }
}

#if defined(__GNUC__) && defined(__x86_64__)
#define PRIORMOTION_VB_AVX2 1

// Sinks of int32 cell offsets (voxel_cells' CellSink<int32_t>) also take put4_32(row, cells, ok):
// 4 offsets (base + cell, int32) and the float32 lane mask, where the crop is the whole test.
// (C++17: the device machine's build has no requires-expressions.)
template <typename Sink, typename = void>
struct Cells32 : std::false_type {};
template <typename Sink>
struct Cells32<Sink, std::void_t<decltype(Sink::kCells32)>>
    : std::integral_constant<bool, Sink::kCells32> {};
template <typename Sink>
constexpr bool kCells32 = Cells32<Sink>::value;

__attribute__((target("avx2"), always_inline)) inline __m256d rounded_pd(__m256d v) {
  asm("" : "+x"(v));  // as rounded(): keeps the product out of an FMA
  return v;
}

// cell_of's pose on 4 lanes (m: per lane R | t of its sweep, row-major): ((R0 x + R1 y) + R2 z) + t0
// in float64, every product rounded (no FMA), then rounded to float32, in place.
__attribute__((target("avx2"), always_inline)) inline void pose_ps(const __m256d (&m)[12], __m128& x,
                                                                   __m128& y, __m128& z) {
  const __m256d xd = _mm256_cvtps_pd(x), yd = _mm256_cvtps_pd(y), zd = _mm256_cvtps_pd(z);
  __m128 o[3];
  for (int r = 0; r < 3; ++r) {
    const __m256d a = rounded_pd(_mm256_mul_pd(m[4 * r], xd));
    const __m256d b = rounded_pd(_mm256_mul_pd(m[4 * r + 1], yd));
    const __m256d c = rounded_pd(_mm256_mul_pd(m[4 * r + 2], zd));
    o[r] = _mm256_cvtpd_ps(_mm256_add_pd(_mm256_add_pd(_mm256_add_pd(a, b), c), m[4 * r + 3]));
  }
  x = o[0];
  y = o[1];
  z = o[2];
}

// The same per-point arithmetic on 4 points per step: every operation is an IEEE-exact packed
// twin of the scalar one (vdivpd, vroundpd floor, vcvtps2pd, vcvtpd2ps with the same rounding), so
// the result is bit-identical. ~2.2 ns/point against ~10 ns scalar. The loop is bound by its
// instruction count (a reciprocal guess for the division and 16-byte row loads both measured
// slower, cpu-2core.md, session 17), so where the crop implies the index ranges (the default
// grid; Params::crop_in_range) it skips their 11 compares and ands, and int32 offsets leave as
// int32 without the 64-bit blend and permute.
template <typename SI, bool kTransform, typename Sink>
__attribute__((target("avx2"))) void bin_rows_avx2(const Params& P, const Segment& s, int64_t lo,
                                                   int64_t hi, Sink& sink) {
  constexpr bool kList = std::is_same_v<SI, ListForm>;
  const __m128 lox = _mm_set1_ps(P.lo32[0]), hix = _mm_set1_ps(P.hi32[0]);
  const __m128 loy = _mm_set1_ps(P.lo32[1]), hiy = _mm_set1_ps(P.hi32[1]);
  const __m128 loz = _mm_set1_ps(P.lo32[2]), hiz = _mm_set1_ps(P.hi32[2]);
  // Per axis the divisor, or the exact reciprocal (Params::inv); the branch on it is uniform.
  const __m256d vx = _mm256_set1_pd(P.exact_inv[0] ? P.inv[0] : P.v[0]);
  const __m256d vy = _mm256_set1_pd(P.exact_inv[1] ? P.inv[1] : P.v[1]);
  const __m256d vz = _mm256_set1_pd(P.exact_inv[2] ? P.inv[2] : P.v[2]);
  const bool mx = P.exact_inv[0], my = P.exact_inv[1], mz = P.exact_inv[2];
  const auto quot = [](__m256d p, __m256d d, bool mul)
                        __attribute__((target("avx2"), always_inline)) {
                          return mul ? _mm256_mul_pd(p, d) : _mm256_div_pd(p, d);
                        };
  const __m256d ox = _mm256_set1_pd(P.off[0]), oy = _mm256_set1_pd(P.off[1]),
                oz = _mm256_set1_pd(P.off[2]);
  const __m256d dx = _mm256_set1_pd(P.dim[0]), dy = _mm256_set1_pd(P.dim[1]),
                dz = _mm256_set1_pd(P.dim[2]);
  // Cell offsets within one sweep are < 2^31: exact in float64, and they fit int32.
  const __m256d sx = _mm256_set1_pd(static_cast<double>(P.out_s[0]));
  const __m256d sy = _mm256_set1_pd(static_cast<double>(P.out_s[1]));
  const __m256d sz = _mm256_set1_pd(static_cast<double>(P.out_s[2]));
  const __m256d zero = _mm256_setzero_pd();
  __m256i sweep_at = _mm256_setzero_si256();  // per lane: Sink::base of its sweep
  __m256d sweep_at_d = _mm256_setzero_pd();    // the same in float64 (kCells32 sinks)
  const bool in_range = P.crop_in_range;
  __m256d m[12];                              // per lane: its sweep's pose
  if constexpr (kList) {
    sweep_at = _mm256_set1_epi64x(sink.base(s.sweep));
    sweep_at_d = _mm256_set1_pd(static_cast<double>(sink.base(s.sweep)));
    if constexpr (kTransform)
      for (int k = 0; k < 12; ++k) m[k] = _mm256_set1_pd(P.tf[12 * s.sweep + k]);
  }
  const float* base = s.base;
  const int64_t s0 = s.s0, s1 = s.s1;
  int64_t i = lo;
  for (; i + 4 <= hi; i += 4) {
    const float* r0 = base + i * s0;
    const float *r1 = r0 + s0, *r2 = r1 + s0, *r3 = r2 + s0;
    __m128 x = _mm_setr_ps(r0[0], r1[0], r2[0], r3[0]);
    __m128 y = _mm_setr_ps(r0[s1], r1[s1], r2[s1], r3[s1]);
    __m128 z = _mm_setr_ps(r0[2 * s1], r1[2 * s1], r2[2 * s1], r3[2 * s1]);
    if constexpr (!kList) {
      // An out-of-range sweep turns the lane's x into NaN (all bits set): the crop drops it.
      int64_t t[4];
      alignas(16) int32_t bad[4];
      for (int k = 0; k < 4; ++k) {
        t[k] = sweep_of<SI>(P, s, i + k);
        bad[k] = -static_cast<int32_t>(t[k] < 0);
        t[k] = t[k] < 0 ? 0 : t[k];  // keeps the base and pose lookups in bounds
      }
      x = _mm_or_ps(x, _mm_castsi128_ps(_mm_load_si128(reinterpret_cast<const __m128i*>(bad))));
      sweep_at = _mm256_setr_epi64x(sink.base(t[0]), sink.base(t[1]), sink.base(t[2]),
                                    sink.base(t[3]));
      if constexpr (kCells32<Sink>)
        sweep_at_d = _mm256_setr_pd(static_cast<double>(sink.base(t[0])), static_cast<double>(sink.base(t[1])),
                                    static_cast<double>(sink.base(t[2])), static_cast<double>(sink.base(t[3])));
      if constexpr (kTransform) {
        const double *a = P.tf + 12 * t[0], *b = P.tf + 12 * t[1], *c = P.tf + 12 * t[2],
                     *d = P.tf + 12 * t[3];
        if (a == b && a == c && a == d)  // sweep-sorted input: one pose for all 4 lanes
          for (int k = 0; k < 12; ++k) m[k] = _mm256_set1_pd(a[k]);
        else
          for (int k = 0; k < 12; ++k) m[k] = _mm256_setr_pd(a[k], b[k], c[k], d[k]);
      }
    }
    if constexpr (kTransform) pose_ps(m, x, y, z);
    const __m128 in = _mm_and_ps(
        _mm_and_ps(_mm_and_ps(_mm_cmpgt_ps(x, lox), _mm_cmplt_ps(x, hix)),
                   _mm_and_ps(_mm_cmpgt_ps(y, loy), _mm_cmplt_ps(y, hiy))),
        _mm_and_ps(_mm_cmpgt_ps(z, loz), _mm_cmplt_ps(z, hiz)));
    const __m256d ix =
        _mm256_sub_pd(_mm256_floor_pd(quot(_mm256_cvtps_pd(x), vx, mx)), ox);
    const __m256d iy =
        _mm256_sub_pd(_mm256_floor_pd(quot(_mm256_cvtps_pd(y), vy, my)), oy);
    const __m256d iz =
        _mm256_sub_pd(_mm256_floor_pd(quot(_mm256_cvtps_pd(z), vz, mz)), oz);
    // Integer-valued and exact (fused or not). Dropped lanes hold garbage here; the sink replaces
    // them (a blend), so it is only ever integer arithmetic.
    const __m256d cd = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(ix, sx), _mm256_mul_pd(iy, sy)),
                                     _mm256_mul_pd(iz, sz));
    if constexpr (kCells32<Sink>) {
      if (in_range) {  // the crop is the whole test; base + offset < 2^31, exact in float64
        sink.put4_32(s.first + i, _mm256_cvttpd_epi32(_mm256_add_pd(cd, sweep_at_d)), in);
        continue;
      }
    }
    const __m256d in64 = _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm_castps_si128(in)));
    const __m256d ok = in_range ? in64 : _mm256_and_pd(
        _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd(ix, zero, _CMP_GE_OQ), _mm256_cmp_pd(ix, dx, _CMP_LT_OQ)),
            _mm256_and_pd(_mm256_cmp_pd(iy, zero, _CMP_GE_OQ), _mm256_cmp_pd(iy, dy, _CMP_LT_OQ))),
        _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd(iz, zero, _CMP_GE_OQ), _mm256_cmp_pd(iz, dz, _CMP_LT_OQ)),
            in64));
    const __m256i at = _mm256_add_epi64(
        sweep_at, _mm256_slli_epi64(_mm256_cvtepi32_epi64(_mm256_cvttpd_epi32(cd)), Sink::kShift));
    sink.put4(s.first + i, at, ok);
  }
  bin_rows<SI, kTransform>(P, s, i, hi, sink);
}

// int32 cells of the list form, 8 points a step, where Params::f32_xy holds (the default grid:
// v = 0.25 m on x and y): poses (if any) in float64 on two halves of 4 as in bin_rows_avx2, then x
// and y in float32 (the crop, p * inv, floor, - off: 8 lanes instead of 4), z in float64 as in
// bin_rows_avx2 (v = 0.4 m has no exact reciprocal), the cell sum in float32 (exact:
// f32_xy_exact). The same cells bit for bit as bin_rows_avx2 with
// about half its instructions a point (its loop is instruction-bound); the host binning of a CUDA
// engine's frame is on that frame's critical path. Rows past the last multiple of 8 go to
// bin_rows_avx2. $PRIORMOTION_VB_F32XY=0 (read once) keeps bin_rows_avx2 for every row.
inline bool f32xy_allowed() {
  static const bool yes = [] {
    const char* v = std::getenv("PRIORMOTION_VB_F32XY");
    return !(v != nullptr && std::string(v) == "0");
  }();
  return yes;
}

template <bool kTransform, typename Sink>
__attribute__((target("avx2"))) void bin_rows_avx2_f32xy(const Params& P, const Segment& s,
                                                         int64_t lo, int64_t hi, Sink& sink) {
  const __m256 lox = _mm256_set1_ps(P.lo32[0]), hix = _mm256_set1_ps(P.hi32[0]);
  const __m256 loy = _mm256_set1_ps(P.lo32[1]), hiy = _mm256_set1_ps(P.hi32[1]);
  const __m256 loz = _mm256_set1_ps(P.lo32[2]), hiz = _mm256_set1_ps(P.hi32[2]);
  // Powers of two and integers below 2^24 (f32_xy_exact): exact in float32.
  const __m256 inx = _mm256_set1_ps(static_cast<float>(P.inv[0]));
  const __m256 iny = _mm256_set1_ps(static_cast<float>(P.inv[1]));
  const __m256 ox = _mm256_set1_ps(static_cast<float>(P.off[0]));
  const __m256 oy = _mm256_set1_ps(static_cast<float>(P.off[1]));
  const __m256 sx = _mm256_set1_ps(static_cast<float>(P.out_s[0]));
  const __m256 sy = _mm256_set1_ps(static_cast<float>(P.out_s[1]));
  const __m256 sz = _mm256_set1_ps(static_cast<float>(P.out_s[2]));
  const __m256 at = _mm256_set1_ps(static_cast<float>(sink.base(s.sweep)));
  const __m256d vz = _mm256_set1_pd(P.exact_inv[2] ? P.inv[2] : P.v[2]);
  const __m256d oz = _mm256_set1_pd(P.off[2]);
  const bool mz = P.exact_inv[2];
  const __m256i dropped = _mm256_set1_epi32(-1);
  __m256d m[12];  // the segment's sweep pose (list form: one sweep a segment)
  if constexpr (kTransform)
    for (int k = 0; k < 12; ++k) m[k] = _mm256_set1_pd(P.tf[12 * s.sweep + k]);
  const float* base = s.base;
  const int64_t s0 = s.s0, s1 = s.s1;
  int32_t* out = sink.out + s.first;
  int64_t i = lo;
  // Rows of at least 4 contiguous floats (x, y, z, then anything: LiDAR arrays are (N, 4) or (N, 5)):
  // one 16-byte load a row and a transpose, 15 instructions for 8 rows' x, y, z instead of ~27
  // element loads and inserts. Anything else (3-column tensors, whose last row's 16-byte load
  // could read past the data; strided columns) loads element by element.
  const bool rows16 = s1 == 1 && s.cols >= 4;
  for (; i + 8 <= hi; i += 8) {
    const float* r = base + i * s0;
    __m256 x, y, z;
    if (rows16) {
      const __m256 a = _mm256_loadu2_m128(r + 4 * s0, r), b = _mm256_loadu2_m128(r + 5 * s0, r + s0);
      const __m256 c = _mm256_loadu2_m128(r + 6 * s0, r + 2 * s0),
                   d = _mm256_loadu2_m128(r + 7 * s0, r + 3 * s0);
      const __m256 ab = _mm256_unpacklo_ps(a, b), cd = _mm256_unpacklo_ps(c, d);  // x x y y
      const __m256 ab2 = _mm256_unpackhi_ps(a, b), cd2 = _mm256_unpackhi_ps(c, d);  // z z w w
      x = _mm256_shuffle_ps(ab, cd, _MM_SHUFFLE(1, 0, 1, 0));
      y = _mm256_shuffle_ps(ab, cd, _MM_SHUFFLE(3, 2, 3, 2));
      z = _mm256_shuffle_ps(ab2, cd2, _MM_SHUFFLE(1, 0, 1, 0));
    } else {
      x = _mm256_setr_ps(r[0], r[s0], r[2 * s0], r[3 * s0], r[4 * s0], r[5 * s0], r[6 * s0], r[7 * s0]);
      r += s1;
      y = _mm256_setr_ps(r[0], r[s0], r[2 * s0], r[3 * s0], r[4 * s0], r[5 * s0], r[6 * s0], r[7 * s0]);
      r += s1;
      z = _mm256_setr_ps(r[0], r[s0], r[2 * s0], r[3 * s0], r[4 * s0], r[5 * s0], r[6 * s0], r[7 * s0]);
    }
    if constexpr (kTransform) {  // bin_rows_avx2's pose, on each half of 4
      __m128 x0 = _mm256_castps256_ps128(x), y0 = _mm256_castps256_ps128(y), z0 = _mm256_castps256_ps128(z);
      __m128 x1 = _mm256_extractf128_ps(x, 1), y1 = _mm256_extractf128_ps(y, 1), z1 = _mm256_extractf128_ps(z, 1);
      pose_ps(m, x0, y0, z0);
      pose_ps(m, x1, y1, z1);
      x = _mm256_set_m128(x1, x0);
      y = _mm256_set_m128(y1, y0);
      z = _mm256_set_m128(z1, z0);
    }
    // The scalar path's strict float32 compares: NaN and +-Inf fail them.
    const __m256 in = _mm256_and_ps(
        _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(x, lox, _CMP_GT_OQ), _mm256_cmp_ps(x, hix, _CMP_LT_OQ)),
                      _mm256_and_ps(_mm256_cmp_ps(y, loy, _CMP_GT_OQ), _mm256_cmp_ps(y, hiy, _CMP_LT_OQ))),
        _mm256_and_ps(_mm256_cmp_ps(z, loz, _CMP_GT_OQ), _mm256_cmp_ps(z, hiz, _CMP_LT_OQ)));
    const __m256 fx = _mm256_sub_ps(_mm256_floor_ps(_mm256_mul_ps(x, inx)), ox);
    const __m256 fy = _mm256_sub_ps(_mm256_floor_ps(_mm256_mul_ps(y, iny)), oy);
    const __m256d z0 = _mm256_cvtps_pd(_mm256_castps256_ps128(z));
    const __m256d z1 = _mm256_cvtps_pd(_mm256_extractf128_ps(z, 1));
    const __m256d q0 = mz ? _mm256_mul_pd(z0, vz) : _mm256_div_pd(z0, vz);
    const __m256d q1 = mz ? _mm256_mul_pd(z1, vz) : _mm256_div_pd(z1, vz);
    const __m256 fz = _mm256_set_m128(_mm256_cvtpd_ps(_mm256_sub_pd(_mm256_floor_pd(q1), oz)),
                                      _mm256_cvtpd_ps(_mm256_sub_pd(_mm256_floor_pd(q0), oz)));
    // Dropped lanes hold garbage (cvtt of a NaN or huge value is 0x80000000): replaced below.
    const __m256 cell = _mm256_add_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(fx, sx), _mm256_mul_ps(fy, sy)), _mm256_mul_ps(fz, sz)),
        at);
    const __m256i c = _mm256_castps_si256(_mm256_blendv_ps(
        _mm256_castsi256_ps(dropped), _mm256_castsi256_ps(_mm256_cvttps_epi32(cell)), in));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + i), c);
  }
  bin_rows_avx2<ListForm, kTransform>(P, s, i, hi, sink);
}

// ATen's choice (it honours ATEN_CPU_CAPABILITY=default, which the tests use to reach the scalar
// path) and the CPU's own report.
inline bool use_avx2() {
  static const bool yes = [] {
    const std::string cap = at::get_cpu_capability();
    return (cap == "AVX2" || cap == "AVX512") && __builtin_cpu_supports("avx2");
  }();
  return yes;
}
#endif

// 4k points per task at least (~10 us with AVX2): at::parallel_for runs min(threads, total /
// grain) tasks, so a 140k-point frame still uses 16 host threads (a CUDA engine's host binning)
// and a single sweep of ~30k points both cores of a small CPU.
constexpr int64_t kPointGrain = 4096;

// segs: the segments holding `total` rows, in row order. Each task bins its rows into its own copy
// of `sink`.
template <typename SI, bool kTransform, typename Sink>
void bin(const Params& P, const std::vector<Segment>& segs, int64_t total, const Sink& sink) {
#ifdef PRIORMOTION_VB_AVX2
  const bool avx2 = use_avx2();
#endif
  at::parallel_for(0, total, kPointGrain, [&](int64_t begin, int64_t end) {
    Sink local = sink;
    // Last segment that starts at or before `begin` (empty segments share a start; any will do).
    auto it = std::upper_bound(segs.begin(), segs.end(), begin,
                               [](int64_t b, const Segment& s) { return b < s.first; });
    for (auto s = it - 1; s != segs.end() && s->first < end; ++s) {
      const int64_t lo = std::max(begin, s->first) - s->first;
      const int64_t hi = std::min(end, s->first + s->n) - s->first;
      if (lo >= hi) continue;
#ifdef PRIORMOTION_VB_AVX2
      if (avx2) {
        if constexpr (std::is_same_v<SI, ListForm> && kCells32<Sink>) {
          if (P.f32_xy && f32xy_allowed()) {
            bin_rows_avx2_f32xy<kTransform>(P, *s, lo, hi, local);
            continue;
          }
        }
        bin_rows_avx2<SI, kTransform>(P, *s, lo, hi, local);
        continue;
      }
#endif
      bin_rows<SI, kTransform>(P, *s, lo, hi, local);
    }
  });
}

// The sweep-index form (list, int32 or int64) and the transform flag as template arguments.
template <typename Sink>
void bin_all(const Params& P, const std::vector<Segment>& segs, int64_t total, at::ScalarType si,
             const Sink& sink) {
  const auto with_tf = [&](auto form) {
    using SI = decltype(form);
    if (P.tf != nullptr)
      bin<SI, true>(P, segs, total, sink);
    else
      bin<SI, false>(P, segs, total, sink);
  };
  if (P.sweep_index == nullptr)
    with_tf(ListForm{});
  else if (si == at::kInt)
    with_tf(int32_t{});
  else
    with_tf(int64_t{});
}

// A checked call's binning inputs: the Params, the (T, 3, 4) pose copy they point into, the
// sweep_index dtype and the segments (list form: segment t is sweep t; indexed form: one).
struct Prepared {
  Params P;
  at::Tensor tf;  // keeps P.tf alive
  at::ScalarType si = at::kLong;
  std::vector<Segment> segs;
  int64_t total = 0;  // rows over all segments
};

inline Prepared prepare(const voxel_scatter_detail::Grid& g, at::TensorList points,
                        const std::optional<at::Tensor>& sweep_index,
                        const std::optional<at::Tensor>& transforms) {
  Prepared r;
  r.P = params_of(g);
  if (transforms.has_value()) {
    r.tf = transforms->narrow(1, 0, 3).contiguous();
    r.P.tf = r.tf.const_data_ptr<double>();
  }
  if (sweep_index.has_value()) {
    r.si = sweep_index->scalar_type();
    r.P.sweep_index = sweep_index->const_data_ptr();
    r.P.si_stride = sweep_index->stride(0);
  }
  r.segs.reserve(points.size());
  for (size_t t = 0; t < points.size(); ++t) {
    const auto& p = points[t];
    r.segs.push_back({p.const_data_ptr<float>(), p.size(0), p.stride(0), p.stride(1),
                      static_cast<int64_t>(t), r.total, p.size(1)});
    r.total += p.size(0);
  }
  return r;
}

}  // namespace priormotion::voxel_binning
