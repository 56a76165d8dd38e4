// SPDX-License-Identifier: Apache-2.0
// 16 fp32 lanes rounded to float32 / bfloat16 / float16 and stored, masked: the counterpart of
// avx512_load.h. Round to nearest even as torch's .to(dtype); bf16 NaN -> 0x7FC0 (c10::BFloat16's
// rounding), with AVX512F/BW alone (no AVX512-BF16 needed). Include only under __x86_64__; callers
// compile their kernels with a target that includes avx512f, avx512bw and avx512vl.
#pragma once

#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <immintrin.h>

#define PM_STORE16_INLINE __attribute__((target("avx512f,avx512bw,avx512vl"), always_inline)) inline

namespace priormotion::avx512 {

PM_STORE16_INLINE void store16(float* p, __mmask16 m, __m512 v) { _mm512_mask_storeu_ps(p, m, v); }
PM_STORE16_INLINE void store16(c10::BFloat16* p, __mmask16 m, __m512 v) {
  const __m512i b = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(b, 16), _mm512_set1_epi32(1));
  __m512i r = _mm512_srli_epi32(_mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF))), 16);
  r = _mm512_mask_mov_epi32(r, _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(r));
}
PM_STORE16_INLINE void store16(c10::Half* p, __mmask16 m, __m512 v) {
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
}

}  // namespace priormotion::avx512
