// SPDX-License-Identifier: Apache-2.0
// The two fused elementwise passes of one SGRU step on the GPU (the convolutions between them are
// cuDNN's, see sgru_step_kernel.cu). Every map is a dense channels-last (P, C) matrix, P = B*H*W:
//   reset pass:   rh = sigmoid(Gc[:, hid:] + Gz[:, hid:]) * h
//   update pass:  h' = h + u * (act(Cc + Cz) - h),  u = sigmoid(Gc[:, :hid] + Gz[:, :hid])
// Gc/Cc are the convolutions of h / rh, Gz/Cz the step-invariant z terms; adding them here instead
// of in a separate kernel costs one more (L2-resident) load per element and saves two launches.
// u is recomputed in the update pass rather than stored by the reset pass: a sigmoid is cheaper
// than a store plus a reload, and the reset pass then writes hid values per pixel, not 2*hid.
//
// Thread layout: a block is (tx, ty) = (channel vectors, pixels); a thread loads V contiguous
// channels with one 128-bit access (V = 16 / sizeof(T)), so a warp reads whole contiguous pixel
// rows. No index division anywhere. All math in fp32 for every storage type; results rounded to T
// once, to nearest even. Where hid is not a multiple of V or a pointer is not 16-byte aligned (odd
// views), the same kernels run with V = 1.
#pragma once

#include <c10/cuda/CUDAException.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>

#include "common/cuda_launch.cuh"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_cuda {

using sgru_step_detail::Candidate;

template <typename T>
struct PassArgs {
  int64_t pixels;    // P = B*H*W
  int hid;
  const T* g_conv;   // (P, 2*hid) conv3x3(h, gate_weight), channels [u | r]
  const T* g_z;      // (P, 2*hid) gate_z
  const T* h;        // (P, hid)
  const T* c_conv;   // (P, hid) conv3x3(rh, cand_weight)    (update pass only)
  const T* c_z;      // (P, hid) cand_z                       (update pass only)
  T* out;            // (P, hid) rh (reset pass) or h' (update pass)
};

constexpr int kThreads = 256;

// sigmoid(x) = 1 / (1 + e^-x) for x >= 0 and e^x / (1 + e^x) for x < 0, with e = exp(-|x|) in
// (0, 1]: no overflow for large |x|, no 1 - s cancellation, one IEEE division (nvcc's default
// -prec-div=true; no fast math). sigmoid(+-inf) = 1, 0; NaN propagates.
__device__ __forceinline__ float sigmoid_f32(float x) {
  const float e = expf(-fabsf(x));
  return (x < 0.0f ? e : 1.0f) / (1.0f + e);
}

// torch's relu keeps NaN (relu(NaN) = NaN).
template <Candidate kAct>
__device__ __forceinline__ float candidate_f32(float x) {
  if constexpr (kAct == Candidate::kTanh) {
    return tanhf(x);
  } else {
    return (x > 0.0f || isnan(x)) ? x : 0.0f;
  }
}

// V contiguous elements, aligned so that one access loads them all (LDG.128 for V*T = 16 bytes).
template <typename T, int V>
struct alignas(sizeof(T) * V) Pack {
  T x[V];
};

template <int V, typename T>
__device__ __forceinline__ void load_f32(const T* __restrict__ p, float (&v)[V]) {
  const Pack<T, V> pk = *reinterpret_cast<const Pack<T, V>*>(p);
#pragma unroll
  for (int i = 0; i < V; ++i) v[i] = static_cast<float>(pk.x[i]);
}

// One 16-byte store of V results, or V scalar stores for V = 1. NB: nvcc splits a plain 16-byte
// struct or uint4 assignment here into scalar stores (each next to its value's computation).
template <int V, typename T>
__device__ __forceinline__ void store_from_f32(T* __restrict__ p, const float (&v)[V]) {
  if constexpr (V * sizeof(T) == 16) {
    uint32_t w[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      if constexpr (sizeof(T) == 4) {
        w[i] = __float_as_uint(v[i]);
      } else {  // c10::Half / c10::BFloat16: .x is the bit pattern, rounded to nearest even
        w[i] = static_cast<uint32_t>(static_cast<T>(v[2 * i]).x) |
               (static_cast<uint32_t>(static_cast<T>(v[2 * i + 1]).x) << 16);
      }
    }
    // __stwb (default write-back policy) pins the 128-bit store: a plain assignment is split again.
    __stwb(reinterpret_cast<uint4*>(p), make_uint4(w[0], w[1], w[2], w[3]));
  } else {
#pragma unroll
    for (int i = 0; i < V; ++i) p[i] = static_cast<T>(v[i]);
  }
}

// Grid-stride over pixels in y, channel vectors in x.
#define PM_SGRU_FOR_EACH_VECTOR(a, V)                                                        \
  for (int64_t px = blockIdx.x * static_cast<int64_t>(blockDim.y) + threadIdx.y;          \
       px < (a).pixels; px += static_cast<int64_t>(gridDim.x) * blockDim.y)                 \
    for (int c = threadIdx.x * (V); c < (a).hid; c += blockDim.x * (V))

template <typename T, int V>
__global__ void __launch_bounds__(kThreads) reset_gate_kernel(const PassArgs<T> a) {
  const int64_t gw = 2 * static_cast<int64_t>(a.hid);
  PM_SGRU_FOR_EACH_VECTOR(a, V) {
    const int64_t gi = px * gw + a.hid + c, hi = px * a.hid + c;
    float g[V], z[V], h[V], o[V];
    load_f32<V>(a.g_conv + gi, g);
    load_f32<V>(a.g_z + gi, z);
    load_f32<V>(a.h + hi, h);
#pragma unroll
    for (int i = 0; i < V; ++i) o[i] = sigmoid_f32(g[i] + z[i]) * h[i];
    store_from_f32<V>(a.out + hi, o);
  }
}

template <typename T, int V, Candidate kAct>
__global__ void __launch_bounds__(kThreads) update_kernel(const PassArgs<T> a) {
  const int64_t gw = 2 * static_cast<int64_t>(a.hid);
  PM_SGRU_FOR_EACH_VECTOR(a, V) {
    const int64_t gi = px * gw + c, hi = px * a.hid + c;
    float g[V], gz[V], cc[V], cz[V], h[V], o[V];
    load_f32<V>(a.g_conv + gi, g);
    load_f32<V>(a.g_z + gi, gz);
    load_f32<V>(a.c_conv + hi, cc);
    load_f32<V>(a.c_z + hi, cz);
    load_f32<V>(a.h + hi, h);
#pragma unroll
    for (int i = 0; i < V; ++i) {
      const float u = sigmoid_f32(g[i] + gz[i]);
      o[i] = fmaf(u, candidate_f32<kAct>(cc[i] + cz[i]) - h[i], h[i]);
    }
    store_from_f32<V>(a.out + hi, o);
  }
}
#undef PM_SGRU_FOR_EACH_VECTOR

template <typename T>
constexpr int kVector = 16 / static_cast<int>(sizeof(T));  // 4 fp32, 8 fp16/bf16

template <typename T>
bool can_vectorize(const PassArgs<T>& a) {
  if (a.hid % kVector<T> != 0) return false;
  for (const void* p : {static_cast<const void*>(a.g_conv), static_cast<const void*>(a.g_z),
                        static_cast<const void*>(a.h), static_cast<const void*>(a.c_conv),
                        static_cast<const void*>(a.c_z), static_cast<const void*>(a.out)})
    if (!cuda_launch::is_aligned16(p)) return false;  // nullptr passes
  return true;
}

// Block (tx, ty): tx = the channel vectors of a pixel (at most a warp; more are looped), ty pixels.
// With tx = hid / V exactly, consecutive threads cover consecutive addresses of the (P, hid) maps.
// The grid is capped (grid-stride beyond it): 16 blocks per SM is far more than this pass needs to
// hide latency.
inline void launch_shape(int64_t pixels, int vectors_per_pixel, int sms, dim3& grid, dim3& block) {
  const int tx = std::min(vectors_per_pixel, 32);
  const int ty = kThreads / tx;
  const int64_t blocks = std::min<int64_t>((pixels + ty - 1) / ty, static_cast<int64_t>(sms) * 16);
  grid = dim3(static_cast<unsigned>(std::max<int64_t>(blocks, 1)));
  block = dim3(tx, ty);
}

template <typename T>
void launch_reset_gate(const PassArgs<T>& a, int sms, cudaStream_t stream) {
  dim3 grid, block;
  if (can_vectorize(a)) {
    launch_shape(a.pixels, a.hid / kVector<T>, sms, grid, block);
    reset_gate_kernel<T, kVector<T>><<<grid, block, 0, stream>>>(a);
  } else {
    launch_shape(a.pixels, a.hid, sms, grid, block);
    reset_gate_kernel<T, 1><<<grid, block, 0, stream>>>(a);
  }
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, Candidate kAct>
void launch_update_as(const PassArgs<T>& a, int sms, cudaStream_t stream) {
  dim3 grid, block;
  if (can_vectorize(a)) {
    launch_shape(a.pixels, a.hid / kVector<T>, sms, grid, block);
    update_kernel<T, kVector<T>, kAct><<<grid, block, 0, stream>>>(a);
  } else {
    launch_shape(a.pixels, a.hid, sms, grid, block);
    update_kernel<T, 1, kAct><<<grid, block, 0, stream>>>(a);
  }
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void launch_update(const PassArgs<T>& a, Candidate act, int sms, cudaStream_t stream) {
  if (act == Candidate::kTanh) return launch_update_as<T, Candidate::kTanh>(a, sms, stream);
  launch_update_as<T, Candidate::kRelu>(a, sms, stream);
}

}  // namespace priormotion::sgru_cuda
