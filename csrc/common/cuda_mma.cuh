// SPDX-License-Identifier: Apache-2.0
// Tensor-core building blocks (sm_80+ mma.sync and ldmatrix) and the element helpers of the fused
// kernels, T is __half or __nv_bfloat16 (the element casts also take float). Fragment layouts of mma.m16n8k16 (lane = threadIdx.x % 32, g = lane / 4,
// q = lane % 4): A (16x16, row-major) a0 = (g, 2q..2q+1), a1 = (g+8, 2q..), a2 = (g, 8+2q..),
// a3 = (g+8, 8+2q..); B (16x8, col-major) b0 = (k 2q..2q+1, n g), b1 = (k 8+2q.., n g);
// C (16x8 fp32) c0,c1 = (g, 2q..2q+1), c2,c3 = (g+8, 2q..).
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>
#include <type_traits>

namespace priormotion::cuda_mma {

// D (16x8 fp32) += A (16x16, row) * B (16x8, col); A/B fragments as packed pairs of T.
template <typename T>
__device__ __forceinline__ void mma_16816(float (&c)[4], const uint32_t (&a)[4], uint32_t b0,
                                          uint32_t b1) {
  if constexpr (std::is_same_v<T, __half>) {
    asm volatile(
        "mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
        "{%8,%9}, {%0,%1,%2,%3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
  } else {
    static_assert(std::is_same_v<T, __nv_bfloat16>, "mma_16816: T is __half or __nv_bfloat16");
    asm volatile(
        "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
        "{%8,%9}, {%0,%1,%2,%3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
  }
}

// Four 8x8 matrices of 16-bit elements from shared memory: lanes 8j..8j+7 give the addresses of
// the 8 rows (16 bytes each, 16-byte aligned) of matrix j; r[j] is this lane's pair of matrix j,
// (row g, columns 2q..2q+1).
__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const void* row) {
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(row));
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(addr));
}

// 16 bytes global -> shared without a register round trip (sm_80+); both addresses 16-byte aligned.
// Completion: cp_async_commit() closes a group, cp_async_wait<N>() waits until <= N groups pend.
__device__ __forceinline__ void cp_async_16(void* smem_dst, const void* gmem_src) {
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(smem_dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(addr), "l"(gmem_src) : "memory");
}
// The same, or 16 zero bytes where !valid (the source is then not read: src-size 0); for halos
// and tails. gmem_src must still be a mapped address (pass the tensor's base).
__device__ __forceinline__ void cp_async_16_or_zero(void* smem_dst, const void* gmem_src, bool valid) {
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(smem_dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(addr), "l"(gmem_src),
               "r"(valid ? 16 : 0)
               : "memory");
}
// The same with the first src_bytes (0..16) bytes read and the rest zero-filled: a 16-byte chunk
// that ends past a buffer's end. gmem_src must be a mapped address even where src_bytes is 0.
__device__ __forceinline__ void cp_async_16_partial(void* smem_dst, const void* gmem_src, int src_bytes) {
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(smem_dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(addr), "l"(gmem_src),
               "r"(src_bytes)
               : "memory");
}
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
template <int N>
__device__ __forceinline__ void cp_async_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N) : "memory");
}

// A packed pair of T (lo in the low half) widened to two floats.
template <typename T>
__device__ __forceinline__ float2 unpack2(uint32_t bits) {
  if constexpr (std::is_same_v<T, __half>) {
    return __half22float2(*reinterpret_cast<const __half2*>(&bits));
  } else {
    return __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&bits));
  }
}

// Two floats -> a packed pair of T (lo in the low half), round to nearest even.
template <typename T>
__device__ __forceinline__ uint32_t pack2(float lo, float hi) {
  uint32_t bits;
  if constexpr (std::is_same_v<T, __half>) {
    const __half2 h = __floats2half2_rn(lo, hi);
    bits = *reinterpret_cast<const uint32_t*>(&h);
  } else {
    const __nv_bfloat162 h = __floats2bfloat162_rn(lo, hi);
    bits = *reinterpret_cast<const uint32_t*>(&h);
  }
  return bits;
}

// A float rounded to nearest even into T (float, __half or __nv_bfloat16), like the CPU casts.
template <typename T>
__device__ __forceinline__ T from_float(float v) {
  if constexpr (std::is_same_v<T, float>) {
    return v;
  } else if constexpr (std::is_same_v<T, __half>) {
    return __float2half_rn(v);
  } else {
    return __float2bfloat16_rn(v);
  }
}

// T (float, __half or __nv_bfloat16) widened to float.
template <typename T>
__device__ __forceinline__ float to_float(T v) {
  if constexpr (std::is_same_v<T, float>) {
    return v;
  } else if constexpr (std::is_same_v<T, __half>) {
    return __half2float(v);
  } else {
    return __bfloat162float(v);
  }
}

// ReLU that keeps NaN (as at::relu; -0 -> +0).
__device__ __forceinline__ float relu_keep_nan(float v) { return v > 0.0f || v != v ? v : 0.0f; }

// v rounded to T (nearest even) and widened back: what a T tensor between two layers holds.
__device__ __forceinline__ float rounded(float v, __half) { return __half2float(__float2half_rn(v)); }
__device__ __forceinline__ float rounded(float v, __nv_bfloat16) {
  return __bfloat162float(__float2bfloat16_rn(v));
}

}  // namespace priormotion::cuda_mma
