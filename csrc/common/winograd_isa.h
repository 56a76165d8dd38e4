// SPDX-License-Identifier: Apache-2.0
// The two vector widths of the float32 Winograd kernels (winograd_core.inc): the same algorithm,
// blocking and coefficients in 16 lanes (AVX-512 F/BW/VL/DQ + FMA) or 8 (AVX2 + FMA). kNV: vectors
// of output channels in a GEMM micro-kernel row, so that its 6 x kNV accumulators, kNV loaded B
// vectors and one broadcast fit the register file. Users that need more per-lane functions (the
// SGRU's sigmoid and tanh) derive from these. Include only under __x86_64__.
#pragma once

#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"

#define PM_WG512_TARGET "avx512f,avx512bw,avx512vl,avx512dq,fma"
#define PM_WG512 __attribute__((target(PM_WG512_TARGET)))
#define PM_WG512_INLINE __attribute__((target(PM_WG512_TARGET), always_inline)) inline

namespace priormotion::winograd {

// Whether this CPU runs the 16-lane kernels (and ATen's capability allows them, so that
// ATEN_CPU_CAPABILITY=avx2 / default reach the narrower paths, as in ATen's own kernels).
inline bool avx512_runs() {
  static const bool ok = avx512::supported() && __builtin_cpu_supports("avx512dq") &&
                         __builtin_cpu_supports("fma");
  return ok;
}

struct Avx512 {
  using V = __m512;
  static constexpr int kLanes = 16, kNV = 4;  // 24 + 4 + 1 of 32 registers
  static PM_WG512_INLINE V zero() { return _mm512_setzero_ps(); }
  static PM_WG512_INLINE V set1(float c) { return _mm512_set1_ps(c); }
  static PM_WG512_INLINE V load(const float* p) { return _mm512_load_ps(p); }
  static PM_WG512_INLINE V loadu(const float* p) { return _mm512_loadu_ps(p); }
  static PM_WG512_INLINE void store(float* p, V v) { _mm512_store_ps(p, v); }
  static PM_WG512_INLINE void storeu(float* p, V v) { _mm512_storeu_ps(p, v); }
  static PM_WG512_INLINE V add(V a, V b) { return _mm512_add_ps(a, b); }
  static PM_WG512_INLINE V sub(V a, V b) { return _mm512_sub_ps(a, b); }
  static PM_WG512_INLINE V mul(V a, V b) { return _mm512_mul_ps(a, b); }
  static PM_WG512_INLINE V fmadd(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  // ReLU with NaN kept: vmaxps returns its second operand when one is NaN.
  static PM_WG512_INLINE V relu(V x) { return _mm512_max_ps(_mm512_setzero_ps(), x); }
  // inf, -inf, quiet or signalling NaN.
  static PM_WG512_INLINE unsigned non_finite(V v) { return _mm512_fpclass_ps_mask(v, 0x99); }
};

struct Avx2 {
  using V = __m256;
  static constexpr int kLanes = 8, kNV = 2;  // 12 + 2 + 1 of 16 registers
  static PM_AVX2_INLINE V zero() { return _mm256_setzero_ps(); }
  static PM_AVX2_INLINE V set1(float c) { return _mm256_set1_ps(c); }
  static PM_AVX2_INLINE V load(const float* p) { return _mm256_load_ps(p); }
  static PM_AVX2_INLINE V loadu(const float* p) { return _mm256_loadu_ps(p); }
  static PM_AVX2_INLINE void store(float* p, V v) { _mm256_store_ps(p, v); }
  static PM_AVX2_INLINE void storeu(float* p, V v) { _mm256_storeu_ps(p, v); }
  static PM_AVX2_INLINE V add(V a, V b) { return _mm256_add_ps(a, b); }
  static PM_AVX2_INLINE V sub(V a, V b) { return _mm256_sub_ps(a, b); }
  static PM_AVX2_INLINE V mul(V a, V b) { return _mm256_mul_ps(a, b); }
  static PM_AVX2_INLINE V fmadd(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  // ReLU with NaN kept: vmaxps returns its second operand when one is NaN.
  static PM_AVX2_INLINE V relu(V x) { return _mm256_max_ps(_mm256_setzero_ps(), x); }
  // x - x is 0 for finite x and NaN for inf or NaN.
  static PM_AVX2_INLINE unsigned non_finite(V v) {
    return static_cast<unsigned>(
        _mm256_movemask_ps(_mm256_cmp_ps(_mm256_sub_ps(v, v), _mm256_setzero_ps(), _CMP_NEQ_UQ)));
  }
};

}  // namespace priormotion::winograd
