// SPDX-License-Identifier: Apache-2.0
// The fp32 AVX-512 math of the SGRU gate passes (sigmoid, tanh, relu, the 16-lane loads and stores),
// shared by the direct path (sgru_step_kernel.cpp) and the Winograd path (winograd_f32.cpp) so that
// both apply exactly the same pointwise functions. Include only under __x86_64__.
#pragma once

#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <immintrin.h>

#include <cstdint>
#include <cstring>
#include <type_traits>

#include "common/avx512_load.h"

// NB: GCC 12's AVX-512 headers make their "undefined" vectors as `__m512 __Y = __Y;`, which
// -Wmaybe-uninitialized reports wherever they inline (GCC bug 105593, fixed in GCC 13). Includers
// that inline these functions push the same suppression around their kernels.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

namespace priormotion::sgru_avx512 {

#define PM_AVX512_TARGET "avx512f,avx512bw,avx512vl,avx512dq,avx512bf16,fma"
#define PM_AVX512 __attribute__((target(PM_AVX512_TARGET)))
#define PM_AVX512_INLINE __attribute__((target(PM_AVX512_TARGET), always_inline)) inline

// 16 lanes of T <-> fp32. bf16 -> fp32 is exact (a shift); fp32 -> bf16/fp16 rounds to nearest
// even.
using avx512::load16;  // common/avx512_load.h
PM_AVX512_INLINE void store16(float* p, __mmask16 m, __m512 v) { _mm512_mask_storeu_ps(p, m, v); }
PM_AVX512_INLINE void store16(c10::BFloat16* p, __mmask16 m, __m512 v) {
  const __m256bh b = _mm512_cvtneps_pbh(v);
  __m256i raw;
  std::memcpy(&raw, &b, sizeof(raw));
  _mm256_mask_storeu_epi16(p, m, raw);
}
PM_AVX512_INLINE void store16(c10::Half* p, __mmask16 m, __m512 v) {
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
}

// For y <= 0: y = n*ln2 + r with |r| <= ln2/2 (Cody-Waite: n*ln2_hi is exact for |n| < 2^9), and
// q = expm1(r) = r + r^2 P(r), P fitted here (Lawson's iteration) to the minimax relative error of
// q. Full accuracy (fp32, fp16 data): P of degree 4, 1.3e-8 exact / 9.3e-8 (< 1 ulp) evaluated in
// fp32. kFast (bf16 data, whose ulp is 2^-8): degree 2, 2.1e-5, two FMAs fewer.
// y is clamped at -104 (exp underflows to 0 there), which also makes -inf finite; NaN passes
// through (vmaxps returns its 2nd operand when one is NaN).
template <bool kFast>
PM_AVX512_INLINE void exp_reduce(__m512 y, __m512& n, __m512& q) {
  y = _mm512_max_ps(_mm512_set1_ps(-104.0f), y);
  n = _mm512_roundscale_ps(_mm512_mul_ps(y, _mm512_set1_ps(1.44269504088896341f)),
                           _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145751953125f), y);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.42860682030941723212e-6f), r);
  __m512 p;
  if constexpr (kFast) {
    p = _mm512_set1_ps(4.160994291e-02f);
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.674961448e-01f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.000165105e-01f));
  } else {
    p = _mm512_set1_ps(1.388250967e-03f);
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.366511203e-03f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.166720062e-02f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.666654348e-01f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.999999702e-01f));
  }
  q = _mm512_fmadd_ps(_mm512_mul_ps(r, r), p, r);
}

// 1/d for d in [1, 2]: vrcp14ps (relative error < 2^-14), refined by one Newton step (< 2^-27
// before rounding, so within 1 ulp) unless kFast; a fifth of the cost of vdivps either way (these
// passes are compute-bound).
template <bool kFast>
PM_AVX512_INLINE __m512 recip_1_2(__m512 d) {
  const __m512 r = _mm512_rcp14_ps(d);
  if constexpr (kFast) return r;
  return _mm512_fmadd_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(1.0f)), r);
}

PM_AVX512_INLINE __m512 sign_mask() {
  return _mm512_castsi512_ps(_mm512_set1_epi32(static_cast<int>(0x80000000u)));
}

// sigmoid(x) with e = exp(-|x|) in (0, 1]: s = 1 / (1 + e) is sigmoid(|x|), and sigmoid(x) = e * s
// for x < 0 (no 1 - s cancellation, and no overflow for very negative x). Max error 3 ulp of fp32
// (measured: tests/test_sgru_step.py), 1e-4 relative with kFast; sigmoid(+-inf) = 1, 0 and
// sigmoid(NaN) = NaN.
template <bool kFast>
PM_AVX512_INLINE __m512 sigmoid16(__m512 x) {
  __m512 n, q;
  exp_reduce<kFast>(_mm512_or_ps(x, sign_mask()), n, q);  // -|x|
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 e = _mm512_scalef_ps(_mm512_add_ps(q, one), n);
  const __m512 s = recip_1_2<kFast>(_mm512_add_ps(one, e));
  return _mm512_mask_mul_ps(s, _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ), e, s);
}

// tanh(x) = sign(x) * -m / (2 + m), m = expm1(-2|x|) = 2^n (1 + q) - 1 in [-1, 0]. For n = 0
// (|x| < 0.17) m = q with no cancellation, so small arguments keep full relative accuracy
// (tanh(1e-30) = 1e-30); elsewhere |m| >= 0.29. Max error 3 ulp of fp32 (measured, as above), 1e-4
// relative with kFast; tanh(+-inf) = +-1, tanh(NaN) = NaN.
template <bool kFast>
PM_AVX512_INLINE __m512 tanh16(__m512 x) {
  __m512 n, q;
  exp_reduce<kFast>(_mm512_mul_ps(_mm512_andnot_ps(sign_mask(), x), _mm512_set1_ps(-2.0f)), n, q);
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 p2 = _mm512_scalef_ps(one, n);
  const __m512 m = _mm512_fmadd_ps(p2, q, _mm512_sub_ps(p2, one));
  const __m512 t = _mm512_mul_ps(m, recip_1_2<kFast>(_mm512_add_ps(_mm512_set1_ps(2.0f), m)));
  // t = -tanh|x|. Sign bit from x, the rest from t: vpternlogd "a ? b : c" per bit, a = the mask.
  return _mm512_castsi512_ps(_mm512_ternarylogic_epi32(_mm512_castps_si512(sign_mask()),
                                                       _mm512_castps_si512(x),
                                                       _mm512_castps_si512(t), 0xCA));
}

// bf16 results carry 8 significant bits: the gate math keeps fp32 but needs only ~1e-4 accuracy.
template <typename T>
constexpr bool kFastMath = std::is_same_v<T, c10::BFloat16>;

// relu with torch's NaN rule (relu(NaN) = NaN): vmaxps returns its second operand on NaN.
PM_AVX512_INLINE __m512 relu16(__m512 x) { return _mm512_max_ps(_mm512_setzero_ps(), x); }

PM_AVX512_INLINE __mmask16 tail_mask(int64_t n) {
  return n >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << n) - 1u);
}

}  // namespace priormotion::sgru_avx512

#pragma GCC diagnostic pop
