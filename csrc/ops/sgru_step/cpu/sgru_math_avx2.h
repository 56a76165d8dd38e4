// SPDX-License-Identifier: Apache-2.0
// The fp32 AVX2 math of the SGRU gate passes: sigmoid8, tanh8, relu8, the 8-lane counterparts of
// sgru_math_avx512.h with the same range reduction and polynomials (so the two widths apply the
// same functions up to the reciprocal's last bit). Where AVX-512 has an instruction, AVX2 needs a
// few:
//   scalef (x * 2^n)  2^(n + 64) built in the exponent field, then * 2^-64: both exact but the
//                     last, which rounds once as vscalefps does (n >= -150 can be subnormal);
//   rcp14 (2^-14)     vrcpps (1.5 * 2^-12) and two Newton steps (one with kFast): < 1 ulp;
//   ternarylogic      and / andnot / or.
// Include only under __x86_64__; callers compile their kernels with PM_AVX2_TARGET.
#pragma once

#include <immintrin.h>

#include <cstdint>

#include "common/avx2_vec.h"

namespace priormotion::sgru_avx2 {

using avx2::load8;
using avx2::store8;

// For y <= 0: y = n*ln2 + r, |r| <= ln2/2, q = expm1(r) = r + r^2 P(r): sgru_math_avx512.h's
// exp_reduce, coefficient for coefficient. y is clamped at -104 (NaN passes: vmaxps returns its
// second operand when one is NaN).
template <bool kFast>
PM_AVX2_INLINE void exp_reduce(__m256 y, __m256& n, __m256& q) {
  y = _mm256_max_ps(_mm256_set1_ps(-104.0f), y);
  n = _mm256_round_ps(_mm256_mul_ps(y, _mm256_set1_ps(1.44269504088896341f)),
                      _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693145751953125f), y);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(1.42860682030941723212e-6f), r);
  __m256 p;
  if constexpr (kFast) {
    p = _mm256_set1_ps(4.160994291e-02f);
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.674961448e-01f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.000165105e-01f));
  } else {
    p = _mm256_set1_ps(1.388250967e-03f);
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.366511203e-03f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.166720062e-02f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.666654348e-01f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.999999702e-01f));
  }
  q = _mm256_fmadd_ps(_mm256_mul_ps(r, r), p, r);
}

// x * 2^n for integral n in [-150, 0] (exp_reduce's range): 2^(n + 64) is a normal float, so
// x * 2^(n + 64) is exact for x in [0.5, 2] and the one rounding is the * 2^-64.
PM_AVX2_INLINE __m256 scale_pow2(__m256 x, __m256 n) {
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127 + 64)), 23);
  return _mm256_mul_ps(_mm256_mul_ps(x, _mm256_castsi256_ps(e)), _mm256_set1_ps(0x1p-64f));
}

// 1/d for d in [1, 2]: vrcpps, then Newton steps r' = r + r (1 - d r), each squaring the error.
template <bool kFast>
PM_AVX2_INLINE __m256 recip_1_2(__m256 d) {
  const __m256 one = _mm256_set1_ps(1.0f);
  __m256 r = _mm256_rcp_ps(d);
  r = _mm256_fmadd_ps(r, _mm256_fnmadd_ps(d, r, one), r);
  if constexpr (kFast) return r;
  return _mm256_fmadd_ps(r, _mm256_fnmadd_ps(d, r, one), r);
}

PM_AVX2_INLINE __m256 sign_mask() {
  return _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int>(0x80000000u)));
}

// sigmoid(x): e = exp(-|x|), s = 1 / (1 + e), e * s for x < 0 (sgru_math_avx512.h: sigmoid16).
template <bool kFast>
PM_AVX2_INLINE __m256 sigmoid8(__m256 x) {
  __m256 n, q;
  exp_reduce<kFast>(_mm256_or_ps(x, sign_mask()), n, q);  // -|x|
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 e = scale_pow2(_mm256_add_ps(q, one), n);
  const __m256 s = recip_1_2<kFast>(_mm256_add_ps(one, e));
  return _mm256_blendv_ps(s, _mm256_mul_ps(e, s), _mm256_cmp_ps(x, _mm256_setzero_ps(), _CMP_LT_OQ));
}

// tanh(x) = sign(x) * -m / (2 + m), m = expm1(-2|x|) = 2^n (1 + q) - 1 (sgru_math_avx512.h: tanh16).
template <bool kFast>
PM_AVX2_INLINE __m256 tanh8(__m256 x) {
  __m256 n, q;
  exp_reduce<kFast>(_mm256_mul_ps(_mm256_andnot_ps(sign_mask(), x), _mm256_set1_ps(-2.0f)), n, q);
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 p2 = scale_pow2(one, n);
  const __m256 m = _mm256_fmadd_ps(p2, q, _mm256_sub_ps(p2, one));
  const __m256 t = _mm256_mul_ps(m, recip_1_2<kFast>(_mm256_add_ps(_mm256_set1_ps(2.0f), m)));
  // t = -tanh|x| <= 0 (or NaN): the sign bit from x, the rest from t.
  return _mm256_or_ps(_mm256_and_ps(sign_mask(), x), _mm256_andnot_ps(sign_mask(), t));
}

// relu with torch's NaN rule (relu(NaN) = NaN): vmaxps returns its second operand on NaN.
PM_AVX2_INLINE __m256 relu8(__m256 x) { return _mm256_max_ps(_mm256_setzero_ps(), x); }

}  // namespace priormotion::sgru_avx2
