// SPDX-License-Identifier: Apache-2.0
// 8 lanes of float32 / bfloat16 / float16 widened to fp32 (exact for all three) and stored back
// rounded: the loads and stores the AVX2 CPU kernels share (the 8-lane counterpart of
// avx512_load.h / avx512_store.h, for CPUs without AVX-512, e.g. AMD Zen 2/3 and most client x86).
// AVX2 has no lane masks for 16-bit elements, so a partial vector (n < 8 lanes) goes through a
// zeroed 32-byte buffer: tails only, never the body of a loop.
// Include only under __x86_64__; callers compile their kernels with PM_AVX2_TARGET.
#pragma once

#include <ATen/Version.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <immintrin.h>

#include <cstdint>
#include <cstring>
#include <string>

#define PM_AVX2_TARGET __attribute__((target("avx2,fma,f16c")))
#define PM_AVX2_INLINE __attribute__((target("avx2,fma,f16c"), always_inline)) inline

namespace priormotion::avx2 {

// Whether the AVX2 kernels run: the CPU has AVX2, FMA and F16C, and ATen's CPU capability is AVX2
// or AVX512 (so ATEN_CPU_CAPABILITY=default, which the tests use, selects the portable paths; the
// AVX-512 kernels, where they exist, are tried first). Checked once.
inline bool supported() {
  static const bool ok = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                         __builtin_cpu_supports("f16c") && at::get_cpu_capability() != "DEFAULT";
  return ok;
}

PM_AVX2_INLINE __m256 load8(const float* p) { return _mm256_loadu_ps(p); }
// bf16 -> fp32: the 16 bits become the high half of the fp32 word.
PM_AVX2_INLINE __m256 load8(const c10::BFloat16* p) {
  const __m128i raw = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(raw), 16));
}
PM_AVX2_INLINE __m256 load8(const c10::Half* p) {
  return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}

// The first n lanes (0 <= n <= 8) of p, the others 0.
template <typename T>
PM_AVX2_INLINE __m256 load8(const T* p, int64_t n) {
  if (n >= 8) return load8(p);
  alignas(32) T buf[8] = {};
  std::memcpy(buf, p, static_cast<size_t>(n > 0 ? n : 0) * sizeof(T));
  return load8(static_cast<const T*>(buf));
}

PM_AVX2_INLINE void store8(float* p, __m256 v) { _mm256_storeu_ps(p, v); }
// fp32 -> bf16 rounded to nearest even as c10::BFloat16 (NaN -> 0x7FC0), as avx512_store.h.
PM_AVX2_INLINE void store8(c10::BFloat16* p, __m256 v) {
  const __m256i b = _mm256_castps_si256(v);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(b, 16), _mm256_set1_epi32(1));
  __m256i r = _mm256_srli_epi32(_mm256_add_epi32(b, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7FFF))), 16);
  const __m256i nan = _mm256_castps_si256(_mm256_cmp_ps(v, v, _CMP_UNORD_Q));
  r = _mm256_blendv_epi8(r, _mm256_set1_epi32(0x7FC0), nan);
  // 8 x 32-bit (each < 2^16) -> 8 x 16-bit: packus works within 128-bit halves, then one permute.
  const __m256i packed = _mm256_permute4x64_epi64(_mm256_packus_epi32(r, r), 0x08);
  _mm_storeu_si128(reinterpret_cast<__m128i*>(p), _mm256_castsi256_si128(packed));
}
PM_AVX2_INLINE void store8(c10::Half* p, __m256 v) {
  _mm_storeu_si128(reinterpret_cast<__m128i*>(p),
                   _mm256_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
}

// The first n lanes (0 <= n <= 8) of v to p; nothing past them is written.
template <typename T>
PM_AVX2_INLINE void store8(T* p, __m256 v, int64_t n) {
  if (n >= 8) return store8(p, v);
  alignas(32) T buf[8];
  store8(static_cast<T*>(buf), v);
  std::memcpy(p, buf, static_cast<size_t>(n > 0 ? n : 0) * sizeof(T));
}

// Sum of the 8 lanes: ((l0+l4) + (l2+l6)) + ((l1+l5) + (l3+l7)), a fixed order.
PM_AVX2_INLINE float reduce_add8(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}

}  // namespace priormotion::avx2
