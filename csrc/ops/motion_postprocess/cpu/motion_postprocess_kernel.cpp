// SPDX-License-Identifier: Apache-2.0
// CPU kernel of motion_postprocess: cumulative sum of the T increments, the three MotionNet masks,
// and the masked write, in one pass per row of cells. With AVX-512, 16 cells at a time: their 2T
// increments are first copied (widened to float64, exact) into a small transposed block, then the
// two passes (the sums for the mask, the running sums for the output) run on 8 float64 lanes with
// the scalar path's additions in the scalar path's order, so every bit is the same. The scalar path
// spent ~4 ms on one 256 x 256 frame on 2 cores (7% of a bf16 MotionNet frame), in strided scalar
// float64 adds. Without AVX-512, AVX2 runs the same steps on 4 float64 lanes (cells4x4_avx2).
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#define PM_PP_X86 1
#define PM_PP_TARGET __attribute__((target("avx512f,avx512vl")))
// AVX2 without FMA on purpose: GCC writes _mm256_mul_pd / _mm256_add_pd as vector arithmetic, which
// it may contract into an FMA where the target has one; the scalar path rounds the product first.
#define PM_PP_AVX2 __attribute__((target("avx2")))
#endif

#include "ops/motion_postprocess/motion_postprocess.h"

namespace priormotion {
namespace {

// argmax with torch's semantics: the first NaN wins, otherwise the first maximum.
template <typename T>
inline int64_t argmax_strided(const T* p, int64_t n, int64_t stride) {
  using acc_t = at::opmath_type<T>;  // exact widening: no ties that the input does not have
  int64_t best = 0;
  acc_t bv = static_cast<acc_t>(p[0]);
  for (int64_t i = 1; i < n && !std::isnan(bv); ++i) {
    const acc_t v = static_cast<acc_t>(p[i * stride]);
    if (v > bv || std::isnan(v)) {
      bv = v;
      best = i;
    }
  }
  return best;
}

using motion_postprocess_detail::Params;

// Whether cell (b, h, w) passes the class and state rules (the motion rule needs the sums).
template <typename TI>
inline bool moving_foreground(const Params& p, const TI* cls, const TI* st, int64_t b, int64_t h,
                              int64_t w) {
  return argmax_strided(st + b * p.st_s[0] + h * p.st_s[2] + w * p.st_s[3], 2, p.st_s[1]) == 1 &&
         argmax_strided(cls + b * p.cls_s[0] + h * p.cls_s[2] + w * p.cls_s[3], p.C, p.cls_s[1]) != 0;
}

// Cells [w0, w1) of row (b, h), scalar.
template <typename TI>
void cells_scalar(const Params& p, const TI* inc, const TI* cls, const TI* st, float* out, bool* keep,
                  int64_t b, int64_t h, int64_t w0, int64_t w1, std::vector<double>& acc,
                  std::vector<char>& kept) {
  const int64_t n = w1 - w0;
  const TI* ib = inc + b * p.inc_s[0] + h * p.inc_s[3] + w0 * p.inc_s[4];
  std::fill(acc.begin(), acc.begin() + 2 * n, 0.0);
  for (int64_t t = 0; t < p.T; ++t)
    for (int64_t c = 0; c < 2; ++c) {
      const TI* src = ib + t * p.inc_s[1] + c * p.inc_s[2];
      double* a = acc.data() + c * n;
      for (int64_t w = 0; w < n; ++w) a[w] += static_cast<double>(src[w * p.inc_s[4]]);
    }
  for (int64_t w = 0; w < n; ++w) {
    const double dx = acc[w], dy = acc[n + w];
    // NB: the norm of the float64 sum, compared in float64 (reference: _reference.py).
    const bool moving_enough = std::sqrt(dx * dx + dy * dy) > p.threshold;
    kept[w] = moving_enough && moving_foreground(p, cls, st, b, h, w0 + w);
    keep[(b * p.H + h) * p.W + w0 + w] = kept[w];
  }
  std::fill(acc.begin(), acc.begin() + 2 * n, 0.0);
  for (int64_t t = 0; t < p.T; ++t)
    for (int64_t c = 0; c < 2; ++c) {
      const TI* src = ib + t * p.inc_s[1] + c * p.inc_s[2];
      float* dst = out + (((b * p.T + t) * 2 + c) * p.H + h) * p.W + w0;
      double* a = acc.data() + c * n;
      for (int64_t w = 0; w < n; ++w) {
        a[w] += static_cast<double>(src[w * p.inc_s[4]]);
        dst[w] = kept[w] ? static_cast<float>(a[w]) : 0.0f;
      }
    }
}

#ifdef PM_PP_X86
// sqrt(dx * dx + dy * dy) > threshold on 8 lanes, rounded after each operation as the scalar path
// (the masked forms are builtins, not vector-extension arithmetic: the compiler does not contract
// them into an FMA); NaN compares false.
PM_PP_TARGET inline __mmask8 moving_enough8(__m512d x, __m512d y, __m512d thr) {
  const __mmask8 all = 0xFF;
  const __m512d norm = _mm512_maskz_sqrt_pd(
      all, _mm512_maskz_add_pd(all, _mm512_maskz_mul_pd(all, x, x), _mm512_maskz_mul_pd(all, y, y)));
  return _mm512_cmp_pd_mask(norm, thr, _CMP_GT_OQ);
}

constexpr int kCells = 16;  // cells per vector group: 64 bytes of each float32 plane row

// Cells [w0, w0 + 16) of row (b, h). blk: 2T * 16 doubles of scratch, blk[k][j] = increment k
// (= 2t + c) of cell w0 + j. Two 8-lane halves per component.
template <typename TI>
PM_PP_TARGET void cells16_avx512(const Params& p, const TI* inc, const TI* cls, const TI* st,
                                 float* out, bool* keep, int64_t b, int64_t h, int64_t w0,
                                 double* blk) {
  const TI* ib = inc + b * p.inc_s[0] + h * p.inc_s[3] + w0 * p.inc_s[4];
  for (int64_t t = 0; t < p.T; ++t)
    for (int64_t c = 0; c < 2; ++c) {
      const TI* src = ib + t * p.inc_s[1] + c * p.inc_s[2];
      double* d = blk + (2 * t + c) * kCells;
      for (int j = 0; j < kCells; ++j) d[j] = static_cast<double>(src[j * p.inc_s[4]]);
    }
  __m512d ax0 = _mm512_setzero_pd(), ax1 = ax0, ay0 = ax0, ay1 = ax0;
  for (int64_t t = 0; t < p.T; ++t) {  // the scalar path's sums, lane by lane, in its order
    const double* x = blk + (2 * t) * kCells;
    ax0 = _mm512_add_pd(ax0, _mm512_loadu_pd(x));
    ax1 = _mm512_add_pd(ax1, _mm512_loadu_pd(x + 8));
    ay0 = _mm512_add_pd(ay0, _mm512_loadu_pd(x + kCells));
    ay1 = _mm512_add_pd(ay1, _mm512_loadu_pd(x + kCells + 8));
  }
  const __m512d thr = _mm512_set1_pd(p.threshold);
  unsigned m = moving_enough8(ax0, ay0, thr) |
               (static_cast<unsigned>(moving_enough8(ax1, ay1, thr)) << 8);
  for (int j = 0; j < kCells; ++j) {
    if (((m >> j) & 1) && !moving_foreground(p, cls, st, b, h, w0 + j)) m &= ~(1u << j);
    keep[(b * p.H + h) * p.W + w0 + j] = (m >> j) & 1;
  }
  const __mmask8 m0 = static_cast<__mmask8>(m), m1 = static_cast<__mmask8>(m >> 8);
  ax0 = ax1 = ay0 = ay1 = _mm512_setzero_pd();
  float* row = out + h * p.W + w0;
  const int64_t plane = p.H * p.W;
  for (int64_t t = 0; t < p.T; ++t) {
    const double* x = blk + (2 * t) * kCells;
    ax0 = _mm512_add_pd(ax0, _mm512_loadu_pd(x));
    ax1 = _mm512_add_pd(ax1, _mm512_loadu_pd(x + 8));
    ay0 = _mm512_add_pd(ay0, _mm512_loadu_pd(x + kCells));
    ay1 = _mm512_add_pd(ay1, _mm512_loadu_pd(x + kCells + 8));
    float* dx = row + ((b * p.T + t) * 2) * plane;
    float* dy = dx + plane;
    _mm256_storeu_ps(dx, _mm512_maskz_cvtpd_ps(m0, ax0));  // round to float32, 0 where not kept
    _mm256_storeu_ps(dx + 8, _mm512_maskz_cvtpd_ps(m1, ax1));
    _mm256_storeu_ps(dy, _mm512_maskz_cvtpd_ps(m0, ay0));
    _mm256_storeu_ps(dy + 8, _mm512_maskz_cvtpd_ps(m1, ay1));
  }
}

// cells16_avx512's steps for CPUs without AVX-512: the same 16 cells as 4 groups of 4 float64
// lanes, the same additions in the same order, each operation rounded (no FMA: PM_PP_AVX2).
PM_PP_AVX2 inline unsigned moving_enough4(__m256d x, __m256d y, __m256d thr) {
  const __m256d norm = _mm256_sqrt_pd(_mm256_add_pd(_mm256_mul_pd(x, x), _mm256_mul_pd(y, y)));
  return static_cast<unsigned>(_mm256_movemask_pd(_mm256_cmp_pd(norm, thr, _CMP_GT_OQ)));
}

template <typename TI>
PM_PP_AVX2 void cells4x4_avx2(const Params& p, const TI* inc, const TI* cls, const TI* st,
                              float* out, bool* keep, int64_t b, int64_t h, int64_t w0,
                              double* blk) {
  constexpr int kG = kCells / 4;  // 4 groups of 4 lanes
  const TI* ib = inc + b * p.inc_s[0] + h * p.inc_s[3] + w0 * p.inc_s[4];
  for (int64_t t = 0; t < p.T; ++t)
    for (int64_t c = 0; c < 2; ++c) {
      const TI* src = ib + t * p.inc_s[1] + c * p.inc_s[2];
      double* d = blk + (2 * t + c) * kCells;
      for (int j = 0; j < kCells; ++j) d[j] = static_cast<double>(src[j * p.inc_s[4]]);
    }
  __m256d ax[kG], ay[kG];
  for (int g = 0; g < kG; ++g) ax[g] = ay[g] = _mm256_setzero_pd();
  for (int64_t t = 0; t < p.T; ++t) {
    const double* x = blk + (2 * t) * kCells;
    for (int g = 0; g < kG; ++g) {
      ax[g] = _mm256_add_pd(ax[g], _mm256_loadu_pd(x + 4 * g));
      ay[g] = _mm256_add_pd(ay[g], _mm256_loadu_pd(x + kCells + 4 * g));
    }
  }
  const __m256d thr = _mm256_set1_pd(p.threshold);
  unsigned m = 0;
  for (int g = 0; g < kG; ++g) m |= moving_enough4(ax[g], ay[g], thr) << (4 * g);
  for (int j = 0; j < kCells; ++j) {
    if (((m >> j) & 1) && !moving_foreground(p, cls, st, b, h, w0 + j)) m &= ~(1u << j);
    keep[(b * p.H + h) * p.W + w0 + j] = (m >> j) & 1;
  }
  // Per group, all-ones lanes where kept: the float32 results are and-ed with them (0 elsewhere).
  __m128 kept[kG];
  for (int g = 0; g < kG; ++g) {
    const unsigned q = (m >> (4 * g)) & 0xF;
    kept[g] = _mm_castsi128_ps(_mm_set_epi32(q & 8 ? -1 : 0, q & 4 ? -1 : 0, q & 2 ? -1 : 0, q & 1 ? -1 : 0));
    ax[g] = ay[g] = _mm256_setzero_pd();
  }
  float* row = out + h * p.W + w0;
  const int64_t plane = p.H * p.W;
  for (int64_t t = 0; t < p.T; ++t) {
    const double* x = blk + (2 * t) * kCells;
    float* dx = row + ((b * p.T + t) * 2) * plane;
    float* dy = dx + plane;
    for (int g = 0; g < kG; ++g) {
      ax[g] = _mm256_add_pd(ax[g], _mm256_loadu_pd(x + 4 * g));
      ay[g] = _mm256_add_pd(ay[g], _mm256_loadu_pd(x + kCells + 4 * g));
      _mm_storeu_ps(dx + 4 * g, _mm_and_ps(_mm256_cvtpd_ps(ax[g]), kept[g]));  // round to float32
      _mm_storeu_ps(dy + 4 * g, _mm_and_ps(_mm256_cvtpd_ps(ay[g]), kept[g]));
    }
  }
}
#endif

template <typename TI>
void run(const Params& p, const TI* inc, const TI* cls, const TI* st, float* out, bool* keep) {
  bool vec = false, vec4 = false;
#ifdef PM_PP_X86
  vec = avx512::supported();
  vec4 = !vec && avx2::supported();
#endif
  // Rows of W cells: the T*2 input streams of a row stay in L1/L2 between the two passes.
  at::parallel_for(0, p.B * p.H, 1, [&](int64_t begin, int64_t end) {
    std::vector<double> acc(2 * p.W), blk(vec || vec4 ? 2 * p.T * 16 : 0);
    std::vector<char> kept(p.W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / p.H, h = r % p.H;
      int64_t w0 = 0;
#ifdef PM_PP_X86
      if (vec)
        for (; w0 + kCells <= p.W; w0 += kCells)
          cells16_avx512(p, inc, cls, st, out, keep, b, h, w0, blk.data());
      if (vec4)
        for (; w0 + kCells <= p.W; w0 += kCells)
          cells4x4_avx2(p, inc, cls, st, out, keep, b, h, w0, blk.data());
#endif
      if (w0 < p.W) cells_scalar(p, inc, cls, st, out, keep, b, h, w0, p.W, acc, kept);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> motion_postprocess_cpu(const at::Tensor& inc,
                                                          const at::Tensor& cls,
                                                          const at::Tensor& state,
                                                          double threshold) {
  motion_postprocess_detail::check_inputs(inc, cls, state, threshold);
  TORCH_CHECK(inc.device().is_cpu(), "increments must be a CPU tensor here, got ", describe(inc));
  const Params p = motion_postprocess_detail::params_of(inc, cls, state, threshold);
  auto out = at::empty({p.B, p.T, 2, p.H, p.W}, inc.options().dtype(at::kFloat));
  auto keep = at::empty({p.B, p.H, p.W}, inc.options().dtype(at::kBool));
  if (out.numel() == 0) return {out, keep};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, inc.scalar_type(), "motion_postprocess",
                                  [&] {
                                    run(p, inc.const_data_ptr<scalar_t>(),
                                        cls.const_data_ptr<scalar_t>(),
                                        state.const_data_ptr<scalar_t>(),
                                        out.mutable_data_ptr<float>(), keep.mutable_data_ptr<bool>());
                                  });
  return {out, keep};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("motion_postprocess", &motion_postprocess_cpu);
}

}  // namespace priormotion
