// SPDX-License-Identifier: Apache-2.0
#include "engine/cumulative_motion.h"

#include <ATen/Parallel.h>
#include <ATen/ops/cumsum.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Exception.h>
#include <c10/util/Half.h>

#include <algorithm>
#include <vector>

#include "common/check.h"

#if defined(__x86_64__)
// GCC 12's AVX-512 headers make their "undefined" vectors as `__m512 __Y = __Y;`, which
// -Wmaybe-uninitialized reports wherever they inline (GCC bug 105593, fixed in GCC 13).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#include "common/avx512_store.h"
#define PM_M0_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#endif

namespace priormotion::engine {
namespace {

constexpr int64_t kMaxSteps = 64;  // T * C values of a pixel staged at once (T = 20, C = 2 here)

std::pair<at::Tensor, at::Tensor> aten_path(const at::Tensor& inc, at::ScalarType dtype) {
  at::Tensor m0f = at::cumsum(inc, 1, at::kFloat);
  return {m0f, m0f.to(dtype)};
}

#if defined(__x86_64__)
struct Geometry {
  int64_t B, T, C, H, W;
  int64_t sb, st, sc, sy, sx;  // inc's strides
};

// Row (b, y), pixels [x0, x0 + n), n <= 16: stage each pixel's T*C values (float32), then per
// channel c a float64 running sum over t in 2 x 8 lanes, each step's sum rounded to float32 for the
// output (as ATen's CPU cumsum, which accumulates in float64).
template <typename TI, typename TO>
PM_M0_TARGET void block(const TI* in, float* m0f, TO* m0, const Geometry& g, int64_t b, int64_t y,
                        int64_t x0, int64_t n, float* stage) {
  const int64_t tc = g.T * g.C;
  for (int64_t i = 0; i < n; ++i) {  // stage[i * tc + t * C + c]
    const TI* p = in + b * g.sb + y * g.sy + (x0 + i) * g.sx;
    for (int64_t t = 0; t < g.T; ++t)
      for (int64_t c = 0; c < g.C; ++c) stage[i * tc + t * g.C + c] = static_cast<float>(p[t * g.st + c * g.sc]);
  }
  const __mmask16 m = static_cast<__mmask16>((1u << n) - 1);
  const __m512i lane = _mm512_mullo_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                                          _mm512_set1_epi32(static_cast<int>(tc)));
  const int64_t plane = g.H * g.W;
  for (int64_t c = 0; c < g.C; ++c) {
    __m512d lo = _mm512_setzero_pd(), hi = _mm512_setzero_pd();
    for (int64_t t = 0; t < g.T; ++t) {
      const __m512 v = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, lane, stage + t * g.C + c, 4);
      lo = _mm512_add_pd(lo, _mm512_cvtps_pd(_mm512_castps512_ps256(v)));
      hi = _mm512_add_pd(hi, _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1))));
      const __m512 f = _mm512_castpd_ps(_mm512_insertf64x4(
          _mm512_castps_pd(_mm512_castps256_ps512(_mm512_cvtpd_ps(lo))), _mm256_castps_pd(_mm512_cvtpd_ps(hi)), 1));
      const int64_t o = ((b * g.T + t) * g.C + c) * plane + y * g.W + x0;
      _mm512_mask_storeu_ps(m0f + o, m, f);
      avx512::store16(m0 + o, m, f);
    }
  }
}

// block's steps without AVX-512: the 16 pixels' values staged transposed (stage[(t*C + c)*16 + i],
// zero past n), the float64 running sums in 4 x 4 lanes (each add rounded as ATen's: no FMA can
// form from adds alone), each step's sums rounded to float32 and stored as 2 x 8 lanes.
template <typename TI, typename TO>
PM_AVX2_TARGET void block_avx2(const TI* in, float* m0f, TO* m0, const Geometry& g, int64_t b,
                               int64_t y, int64_t x0, int64_t n, float* stage) {
  const int64_t tc = g.T * g.C;
  for (int64_t k = 0; k < tc; ++k) {
    const TI* p = in + b * g.sb + y * g.sy + x0 * g.sx + (k / g.C) * g.st + (k % g.C) * g.sc;
    for (int64_t i = 0; i < 16; ++i) stage[k * 16 + i] = i < n ? static_cast<float>(p[i * g.sx]) : 0.0f;
  }
  const int64_t plane = g.H * g.W;
  for (int64_t c = 0; c < g.C; ++c) {
    __m256d acc[4] = {_mm256_setzero_pd(), _mm256_setzero_pd(), _mm256_setzero_pd(), _mm256_setzero_pd()};
    for (int64_t t = 0; t < g.T; ++t) {
      const float* v = stage + (t * g.C + c) * 16;
      for (int q = 0; q < 4; ++q) acc[q] = _mm256_add_pd(acc[q], _mm256_cvtps_pd(_mm_loadu_ps(v + 4 * q)));
      const __m256 lo = _mm256_set_m128(_mm256_cvtpd_ps(acc[1]), _mm256_cvtpd_ps(acc[0]));
      const __m256 hi = _mm256_set_m128(_mm256_cvtpd_ps(acc[3]), _mm256_cvtpd_ps(acc[2]));
      const int64_t o = ((b * g.T + t) * g.C + c) * plane + y * g.W + x0;
      avx2::store8(m0f + o, lo, n);
      avx2::store8(m0 + o, lo, n);
      if (n > 8) {
        avx2::store8(m0f + o + 8, hi, n - 8);
        avx2::store8(m0 + o + 8, hi, n - 8);
      }
    }
  }
}

template <typename TI, typename TO>
void run(const at::Tensor& inc, at::Tensor& m0f, at::Tensor& m0, const Geometry& g) {
  const TI* in = inc.const_data_ptr<TI>();
  float* f = m0f.mutable_data_ptr<float>();
  TO* o = m0.mutable_data_ptr<TO>();
  at::parallel_for(0, g.B * g.H, 4, [&](int64_t begin, int64_t end) {
    std::vector<float> stage(16 * g.T * g.C);
    const bool wide = avx512::supported();
    for (int64_t row = begin; row < end; ++row)
      for (int64_t x0 = 0; x0 < g.W; x0 += 16) {
        const int64_t n = std::min<int64_t>(16, g.W - x0);
        if (wide)
          block<TI, TO>(in, f, o, g, row / g.H, row % g.H, x0, n, stage.data());
        else
          block_avx2<TI, TO>(in, f, o, g, row / g.H, row % g.H, x0, n, stage.data());
      }
  });
}
#endif

}  // namespace

bool cumulative_motion_cpu_pass() {
#if defined(__x86_64__)
  return avx512::supported() || avx2::supported();
#else
  return false;
#endif
}

std::pair<at::Tensor, at::Tensor> cumulative_motion_cpu(const at::Tensor& inc, at::ScalarType dtype) {
  TORCH_CHECK(inc.device().is_cpu() && inc.dim() == 5, "cumulative_motion_cpu: inc must be a CPU "
              "(B, T, C, H, W) tensor, got ", inc.sizes(), " on ", inc.device());
  const at::ScalarType ti = inc.scalar_type();
  const bool types = is_float_type(ti) && is_float_type(dtype);
#if defined(__x86_64__)
  if (types && cumulative_motion_cpu_pass() && inc.size(1) * inc.size(2) <= kMaxSteps &&
      inc.numel() > 0) {
    const Geometry g{inc.size(0), inc.size(1), inc.size(2), inc.size(3), inc.size(4),
                     inc.stride(0), inc.stride(1), inc.stride(2), inc.stride(3), inc.stride(4)};
    at::Tensor m0f = at::empty(inc.sizes(), inc.options().dtype(at::kFloat));
    at::Tensor m0 = dtype == at::kFloat ? m0f : at::empty(inc.sizes(), inc.options().dtype(dtype));
    const auto go = [&](auto in_tag, auto out_tag) {
      run<decltype(in_tag), decltype(out_tag)>(inc, m0f, m0, g);
    };
    const auto with_out = [&](auto in_tag) {
      switch (dtype) {
        case at::kFloat: go(in_tag, float{}); break;
        case at::kBFloat16: go(in_tag, c10::BFloat16{}); break;
        default: go(in_tag, c10::Half{}); break;
      }
    };
    switch (ti) {
      case at::kFloat: with_out(float{}); break;
      case at::kBFloat16: with_out(c10::BFloat16{}); break;
      default: with_out(c10::Half{}); break;
    }
    return {m0f, m0};
  }
#endif
  (void)types;
  return aten_path(inc, dtype);
}

}  // namespace priormotion::engine
