// SPDX-License-Identifier: Apache-2.0
// 16 lanes of float32 / bfloat16 / float16 widened to fp32 (exact for all three), masked: the load
// every AVX-512 CPU kernel of this project shares. Include only under __x86_64__; callers compile
// their kernels with a target that includes avx512f, avx512bw and avx512vl.
#pragma once

#include <ATen/Version.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <immintrin.h>

#define PM_LOAD16_INLINE __attribute__((target("avx512f,avx512bw,avx512vl"), always_inline)) inline

namespace priormotion::avx512 {

// Whether this CPU runs the AVX-512 F/BW/VL kernels that use these loads: the CPU has them and
// ATen's CPU capability is AVX512 (so ATEN_CPU_CAPABILITY=avx2 reaches the AVX2 kernels and
// =default the portable ones on any machine, as ATen's own kernels do; the tests use both).
// Checked once.
inline bool supported() {
  static const bool ok = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                         __builtin_cpu_supports("avx512vl") && at::get_cpu_capability() == "AVX512";
  return ok;
}

PM_LOAD16_INLINE __m512 load16(const float* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
// bf16 -> fp32: the 16 bits become the high half of the fp32 word.
PM_LOAD16_INLINE __m512 load16(const c10::BFloat16* p, __mmask16 m) {
  const __m256i raw = _mm256_maskz_loadu_epi16(m, p);
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(raw), 16));
}
PM_LOAD16_INLINE __m512 load16(const c10::Half* p, __mmask16 m) {
  return _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(m, p));
}

}  // namespace priormotion::avx512
