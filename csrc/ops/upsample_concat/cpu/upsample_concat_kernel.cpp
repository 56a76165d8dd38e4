// SPDX-License-Identifier: Apache-2.0
// CPU kernel of upsample_concat. Output pixel (b, y, x) of the channels-last result is
//   [ low[b, :, y / s, x / s]  |  max_t skip[b*T + t, :, y, x] ]
// written in one pass over output rows (at::parallel_for over B*H rows): the low half is a memcpy
// of a C_low run, the skip half a copy (T = 1) or an elementwise max over T runs. Inputs that are
// not channels-last dense are made so first (one copy; the STPN hands dense NHWC maps).
// The max runs in 16 lanes (AVX-512), 8 (AVX2) or scalar (ATEN_CPU_CAPABILITY=default or neither).
// The max propagates NaN like torch.amax. For bf16/fp16 the max is taken in fp32: widening is
// exact and the result is one of the inputs, so narrowing back is exact too.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <cmath>
#include <cstring>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#define PM_UPCAT_X86 1
#endif

#include "ops/upsample_concat/upsample_concat.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;

// NaN-propagating max of two scalars (torch.amax semantics).
inline float nan_max(float a, float b) { return (a != a || a > b) ? a : b; }

template <typename T>
void max_runs_scalar(T* dst, const T* const* src, int64_t frames, int64_t n) {
  for (int64_t c = 0; c < n; ++c) {
    float m = static_cast<float>(src[0][c]);
    for (int64_t t = 1; t < frames; ++t) m = nan_max(m, static_cast<float>(src[t][c]));
    dst[c] = static_cast<T>(m);
  }
}

#ifdef PM_UPCAT_X86
#define PM_UPCAT_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#define PM_UPCAT_INLINE __attribute__((target("avx512f,avx512bw,avx512vl"), always_inline)) inline

using avx512::load16;  // common/avx512_load.h
PM_UPCAT_INLINE void store16(float* p, __m512 v, __mmask16 m) { _mm512_mask_storeu_ps(p, m, v); }
// Exact: v holds a bf16 value widened above, so its low 16 bits are zero (NaN stays NaN).
PM_UPCAT_INLINE void store16(c10::BFloat16* p, __m512 v, __mmask16 m) {
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(_mm512_srli_epi32(_mm512_castps_si512(v), 16)));
}
PM_UPCAT_INLINE void store16(c10::Half* p, __m512 v, __mmask16 m) {
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
}

// max(a, b) returns b when either is NaN; blending a back where a is NaN makes it NaN-propagating.
PM_UPCAT_INLINE __m512 nan_max16(__m512 a, __m512 b) {
  return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(a, a, _CMP_UNORD_Q), _mm512_max_ps(a, b), a);
}

template <typename T>
PM_UPCAT_TARGET void max_runs_avx512(T* dst, const T* const* src, int64_t frames, int64_t n) {
  for (int64_t c = 0; c < n; c += 16) {
    const __mmask16 m = n - c >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << (n - c)) - 1);
    __m512 v = load16(src[0] + c, m);
    for (int64_t t = 1; t < frames; ++t) v = nan_max16(v, load16(src[t] + c, m));
    store16(dst + c, v, m);
  }
}

// The same in 8 lanes (no AVX-512): avx2_vec.h's stores round, which leaves a value that came
// from T unchanged, so they are exact here too.
PM_AVX2_INLINE __m256 nan_max8(__m256 a, __m256 b) {
  return _mm256_blendv_ps(_mm256_max_ps(a, b), a, _mm256_cmp_ps(a, a, _CMP_UNORD_Q));
}

template <typename T>
PM_AVX2_TARGET void max_runs_avx2(T* dst, const T* const* src, int64_t frames, int64_t n) {
  int64_t c = 0;
  for (; c + 8 <= n; c += 8) {
    __m256 v = avx2::load8(src[0] + c);
    for (int64_t t = 1; t < frames; ++t) v = nan_max8(v, avx2::load8(src[t] + c));
    avx2::store8(dst + c, v);
  }
  if (c < n) {
    __m256 v = avx2::load8(src[0] + c, n - c);
    for (int64_t t = 1; t < frames; ++t) v = nan_max8(v, avx2::load8(src[t] + c, n - c));
    avx2::store8(dst + c, v, n - c);
  }
}

#endif

template <typename T>
void run(const T* low, const T* skip, T* out, int64_t B, int64_t Cl, int64_t Cs, int64_t h,
         int64_t w, int64_t s, int64_t frames) {
  const int64_t H = h * s, W = w * s, C = Cl + Cs;
  bool vec = false, vec8 = false;
#ifdef PM_UPCAT_X86
  vec = avx512::supported();
  vec8 = !vec && avx2::supported();
#endif
  // grain: rows of about 64 KiB of output, so tiny maps stay on one thread.
  const int64_t grain = std::max<int64_t>(1, (64 << 10) / std::max<int64_t>(1, W * C * sizeof(T)));
  at::parallel_for(0, B * H, grain, [&](int64_t begin, int64_t end) {
    std::vector<const T*> src(frames), cur(frames);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const T* low_row = low + (b * h + y / s) * w * Cl;
      T* o = out + row * W * C;
      for (int64_t t = 0; t < frames; ++t) src[t] = skip + (((b * frames + t) * H + y) * W) * Cs;
      for (int64_t x = 0; x < W; ++x, o += C) {
        if (Cl) std::memcpy(o, low_row + (x / s) * Cl, Cl * sizeof(T));
        if (!Cs) continue;
        if (frames == 1) {
          std::memcpy(o + Cl, src[0] + x * Cs, Cs * sizeof(T));
          continue;
        }
        for (int64_t t = 0; t < frames; ++t) cur[t] = src[t] + x * Cs;
#ifdef PM_UPCAT_X86
        if (vec) {
          max_runs_avx512(o + Cl, cur.data(), frames, Cs);
          continue;
        }
        if (vec8) {
          max_runs_avx2(o + Cl, cur.data(), frames, Cs);
          continue;
        }
#endif
        max_runs_scalar(o + Cl, cur.data(), frames, Cs);
      }
    }
  });
}

at::Tensor upsample_concat_cpu(const at::Tensor& low_in, const at::Tensor& skip_in, int64_t scale,
                               int64_t skip_frames) {
  upsample_concat_detail::check_inputs(low_in, skip_in, scale, skip_frames);
  TORCH_CHECK(low_in.device().is_cpu(), "low must be a CPU tensor here, got ", describe(low_in));
  const at::Tensor low = low_in.contiguous(kCL), skip = skip_in.contiguous(kCL);
  const int64_t B = low.size(0), Cl = low.size(1), h = low.size(2), w = low.size(3);
  const int64_t Cs = skip.size(1);
  at::Tensor out = at::empty({B, Cl + Cs, h * scale, w * scale}, low.options(), kCL);
  if (out.numel() == 0) return out;
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    run(low.const_data_ptr<T>(), skip.const_data_ptr<T>(), out.mutable_data_ptr<T>(), B, Cl, Cs, h,
        w, scale, skip_frames);
  };
  switch (low.scalar_type()) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("upsample_concat", &upsample_concat_cpu); }

}  // namespace priormotion
