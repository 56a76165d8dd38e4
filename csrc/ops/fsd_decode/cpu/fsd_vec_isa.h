// SPDX-License-Identifier: Apache-2.0
// The vector widths of the FSD decode kernels' CPU passes (fsd_decode's anchor rows,
// fsd_tapsum_decode's rows): 16 lanes with masks (AVX-512) or 8 lanes (AVX2, whose tails go
// through avx2_vec.h's buffered loads), and one lane (Scalar, the portable path of
// fsd_tapsum_decode). Each: lanes, zero, load of n <= lanes elements (the rest 0), relu keeping
// NaN, add, sub, fma, horizontal sum (a fixed order), store of a whole vector of floats.
// A pass is compiled once per width (a target attribute cannot depend on a template argument, and
// these members only inline into a function of their own target).
#pragma once

#include <cstdint>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#define PM_FSD_X86 1
#endif

namespace priormotion::fsd_cpu {

struct Scalar {
  static constexpr int64_t kLanes = 1;
  using V = float;
  static inline V zero() { return 0.0f; }
  template <typename T>
  static inline V load(const T* p, int64_t) { return static_cast<float>(*p); }
  static inline V relu(V x) { return (x > 0.0f || x != x) ? x : 0.0f; }  // torch.relu keeps NaN
  static inline V add(V a, V b) { return a + b; }
  static inline V sub(V a, V b) { return a - b; }
  static inline V fma(V a, V b, V c) { return c + a * b; }
  static inline float sum(V v) { return v; }
  static inline void store(float* p, V v) { *p = v; }
};

#ifdef PM_FSD_X86
#define PM_FSD_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl")))
#define PM_FSD_AVX512_INLINE __attribute__((target("avx512f,avx512bw,avx512vl"), always_inline)) inline

struct Avx512 {
  static constexpr int64_t kLanes = 16;
  using V = __m512;
  static PM_FSD_AVX512_INLINE V zero() { return _mm512_setzero_ps(); }
  template <typename T>
  static PM_FSD_AVX512_INLINE V load(const T* p, int64_t n) {
    return avx512::load16(p, n >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << n) - 1));
  }
  // max(x, 0) returns 0 for NaN x, so blend x back where x is unordered (torch.relu keeps NaN).
  static PM_FSD_AVX512_INLINE V relu(V x) {
    return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, x, _CMP_UNORD_Q),
                                _mm512_max_ps(x, _mm512_setzero_ps()), x);
  }
  static PM_FSD_AVX512_INLINE V add(V a, V b) { return _mm512_add_ps(a, b); }
  static PM_FSD_AVX512_INLINE V sub(V a, V b) { return _mm512_sub_ps(a, b); }
  static PM_FSD_AVX512_INLINE V fma(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  static PM_FSD_AVX512_INLINE float sum(V v) { return _mm512_reduce_add_ps(v); }
  static PM_FSD_AVX512_INLINE void store(float* p, V v) { _mm512_storeu_ps(p, v); }
};
struct Avx2 {
  static constexpr int64_t kLanes = 8;
  using V = __m256;
  static PM_AVX2_INLINE V zero() { return _mm256_setzero_ps(); }
  template <typename T>
  static PM_AVX2_INLINE V load(const T* p, int64_t n) { return avx2::load8(p, n); }
  static PM_AVX2_INLINE V relu(V x) {
    return _mm256_blendv_ps(_mm256_max_ps(x, _mm256_setzero_ps()), x, _mm256_cmp_ps(x, x, _CMP_UNORD_Q));
  }
  static PM_AVX2_INLINE V add(V a, V b) { return _mm256_add_ps(a, b); }
  static PM_AVX2_INLINE V sub(V a, V b) { return _mm256_sub_ps(a, b); }
  static PM_AVX2_INLINE V fma(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  static PM_AVX2_INLINE float sum(V v) { return avx2::reduce_add8(v); }
  static PM_AVX2_INLINE void store(float* p, V v) { _mm256_storeu_ps(p, v); }
};
#endif

}  // namespace priormotion::fsd_cpu
