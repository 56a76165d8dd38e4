// SPDX-License-Identifier: Apache-2.0
// The vector widths of the FSD decode kernels' CPU passes (fsd_decode's anchor rows,
// fsd_tapsum_decode's rows): 16 lanes with masks (AVX-512) or 8 lanes (AVX2, whose tails go
// through avx2_vec.h's buffered loads), and one lane (Scalar, the portable path of
// fsd_tapsum_decode). Each: lanes, zero, set1, load of n <= lanes elements (the rest 0), relu
// keeping NaN, add, sub, fma, horizontal sum (a fixed order), store of a whole vector of floats,
// transpose_sum (lanes vectors -> one vector of their horizontal sums, each one's lanes added
// only to each other, in a fixed order) and store_n (n <= lanes lanes rounded to T as
// c10's conversions: nearest even, bf16 NaN -> 0x7FC0).
// A pass is compiled once per width (a target attribute cannot depend on a template argument, and
// these members only inline into a function of their own target).
#pragma once

#include <cstdint>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#include "common/avx512_store.h"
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
  static inline V set1(float x) { return x; }
  static inline V transpose_sum(const V* a) { return a[0]; }
  template <typename T>
  static inline void store_n(T* p, V v, int64_t) { *p = static_cast<T>(v); }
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
  static PM_FSD_AVX512_INLINE V set1(float x) { return _mm512_set1_ps(x); }
  // Lane p of the result = the sum of a[p]'s 16 lanes, for p < 16: four levels of 128-bit block
  // and in-block shuffles, each adding two halves of the same vector's partial sums (45 shuffles
  // and adds for 16 sums instead of 16 horizontal reductions of 8 steps each), then one permute:
  // after the levels lane 4i + g holds the sum of a[4g + i].
  static PM_FSD_AVX512_INLINE V transpose_sum(const V* a) {
    V y[4];
    for (int q = 0; q < 4; ++q) {
      const V x0 = _mm512_add_ps(_mm512_shuffle_f32x4(a[4 * q], a[4 * q + 1], 0x44),
                                 _mm512_shuffle_f32x4(a[4 * q], a[4 * q + 1], 0xEE));
      const V x1 = _mm512_add_ps(_mm512_shuffle_f32x4(a[4 * q + 2], a[4 * q + 3], 0x44),
                                 _mm512_shuffle_f32x4(a[4 * q + 2], a[4 * q + 3], 0xEE));
      // block i of y[q]: four partial sums of a[4q + i]
      y[q] = _mm512_add_ps(_mm512_shuffle_f32x4(x0, x1, 0x88), _mm512_shuffle_f32x4(x0, x1, 0xDD));
    }
    const V z0 = _mm512_add_ps(_mm512_shuffle_ps(y[0], y[1], 0x44), _mm512_shuffle_ps(y[0], y[1], 0xEE));
    const V z1 = _mm512_add_ps(_mm512_shuffle_ps(y[2], y[3], 0x44), _mm512_shuffle_ps(y[2], y[3], 0xEE));
    const V r = _mm512_add_ps(_mm512_shuffle_ps(z0, z1, 0x88), _mm512_shuffle_ps(z0, z1, 0xDD));
    return _mm512_permutexvar_ps(_mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15), r);
  }
  template <typename T>
  static PM_FSD_AVX512_INLINE void store_n(T* p, V v, int64_t n) {
    avx512::store16(p, n >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << n) - 1), v);
  }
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
  static PM_AVX2_INLINE V set1(float x) { return _mm256_set1_ps(x); }
  // Lane p = the sum of a[p]'s 8 lanes (as Avx512's, three levels): after them lane 4b + g holds
  // the sum of a[2g + b].
  static PM_AVX2_INLINE V transpose_sum(const V* a) {
    V x[4];
    for (int q = 0; q < 4; ++q)  // block b of x[q]: four partial sums of a[2q + b]
      x[q] = _mm256_add_ps(_mm256_permute2f128_ps(a[2 * q], a[2 * q + 1], 0x20),
                           _mm256_permute2f128_ps(a[2 * q], a[2 * q + 1], 0x31));
    const V z0 = _mm256_add_ps(_mm256_shuffle_ps(x[0], x[1], 0x44), _mm256_shuffle_ps(x[0], x[1], 0xEE));
    const V z1 = _mm256_add_ps(_mm256_shuffle_ps(x[2], x[3], 0x44), _mm256_shuffle_ps(x[2], x[3], 0xEE));
    const V r = _mm256_add_ps(_mm256_shuffle_ps(z0, z1, 0x88), _mm256_shuffle_ps(z0, z1, 0xDD));
    return _mm256_permutevar8x32_ps(r, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
  }
  template <typename T>
  static PM_AVX2_INLINE void store_n(T* p, V v, int64_t n) { avx2::store8(p, v, n); }
};
#endif

}  // namespace priormotion::fsd_cpu
