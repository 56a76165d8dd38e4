// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of fsd_tapsum_decode (the rule: fsd_tapsum_decode.h and the Python reference; the
// CPU kernel's order of operations, so the class values have its bits). One thread per output
// pixel and group of steps (grid-stride), consecutive threads consecutive X: the K output planes
// are written coalesced, and the threads of one low-resolution cell (s x s pixels, s = 4 for FSD)
// read the same sums, which L1 serves. A pixel of phase class (cy, cx) reads 1, 3 or 9 values per
// channel (4 on average at s = 4), against one corner value in fsd_decode, but the sums map is
// 9*C channels at h x w where the corners are s*s*C at (h+1) x (w+1): 3.4x fewer bytes at FSD's
// shapes, and the 1x1 convolution that makes them is 7.1x fewer MACs than the corner convolution.
// The 1x1 weight and bias (K*C + K floats) are staged in shared memory once per block.
#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <type_traits>

#include "ops/fsd_decode/cuda/fsd_decode_launch.cuh"
#include "ops/fsd_tapsum_decode/fsd_tapsum_decode.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;
using fsd_tapsum_decode_detail::kAfter;
using fsd_tapsum_decode_detail::kAll;
using fsd_tapsum_decode_detail::kBefore;

struct Params {
  int64_t B, T, C, K, H, W, h, w, s;
  int64_t stride_b, stride_t;  // sums map of (b, t): sums + b*stride_b + t*stride_t
  int64_t per;                 // steps per thread: thread group g decodes steps [g*per, g*per + per)
};

__device__ __forceinline__ int phase_class(int q, int s) { return q == 0 ? kBefore : q == s - 1 ? kAfter : kAll; }

// Class (cy, cx)'s value of one channel (or one vector of channels: Load returns N floats) at
// low-resolution cell (i, j): along x first, then along y, as the CPU kernel. load(ty, tx, r, col,
// out) fills out[] with block (ty, tx) at (r, col), zeros outside the map.
template <int N, typename Load>
__device__ __forceinline__ void class_value(Load load, int cy, int cx, int i, int j, float* e) {
  float a[N], u[N], v[N];
  const auto xv = [&](int ty, int r, float* out) {
    load(ty, kAll, r, j, out);
    if (cx == kAll) return;
    const int off = cx == kBefore ? -1 : 1;
    load(ty, cx, r, j + off, u);
    load(ty, cx, r, j, v);
#pragma unroll
    for (int n = 0; n < N; ++n) out[n] = out[n] + (u[n] - v[n]);
  };
  xv(kAll, i, e);
  if (cy == kAll) return;
  const int off = cy == kBefore ? -1 : 1;
  float b[N];
  xv(cy, i + off, a);
  xv(cy, i, b);
#pragma unroll
  for (int n = 0; n < N; ++n) e[n] = e[n] + (a[n] - b[n]);
}

__device__ __forceinline__ float relu_keep_nan(float x) { return (x > 0.0f || x != x) ? x : 0.0f; }

// Any C, K and dtypes (sums S = float32 or T): one channel at a time, the K outputs in chunks of 8
// accumulators.
template <typename T, typename S>
__global__ void fsd_tapsum_decode_kernel(const S* __restrict__ sums, const T* __restrict__ base,
                                         const float* __restrict__ wt, const float* __restrict__ bias,
                                         T* __restrict__ out, Params p) {
  extern __shared__ float smem[];  // weight (K*C) then bias (K)
  for (int64_t i = threadIdx.x; i < p.K * p.C + p.K; i += blockDim.x)
    smem[i] = i < p.K * p.C ? wt[i] : bias[i - p.K * p.C];
  __syncthreads();
  constexpr int kChunk = 8;
  const int64_t HW = p.H * p.W, pixels = p.B * HW, SC = 9 * p.C;
  const int64_t groups = (p.T + p.per - 1) / p.per;
  const int s = static_cast<int>(p.s), h = static_cast<int>(p.h), w = static_cast<int>(p.w);
  for (int64_t idx = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; idx < pixels * groups;
       idx += int64_t(gridDim.x) * blockDim.x) {
    const int64_t g = idx / pixels, pix = idx - g * pixels;
    const int X = static_cast<int>(pix % p.W), Y = static_cast<int>((pix / p.W) % p.H);
    const int64_t b = pix / HW;
    const int i = Y / s, j = X / s, cy = phase_class(Y % s, s), cx = phase_class(X % s, s);
    const T* bp = base + pix * p.C;
    const int64_t t1 = min(p.T, (g + 1) * p.per);
    for (int64_t t = g * p.per; t < t1; ++t) {
      const S* smap = sums + b * p.stride_b + t * p.stride_t;
      for (int64_t k0 = 0; k0 < p.K; k0 += kChunk) {
        const int nk = static_cast<int>(p.K - k0 < kChunk ? p.K - k0 : kChunk);
        float acc[kChunk];
#pragma unroll
        for (int k = 0; k < kChunk; ++k) acc[k] = 0.0f;
        for (int64_t c = 0; c < p.C; ++c) {
          const auto load = [&](int ty, int tx, int r, int col, float* o) {
            o[0] = (r < 0 || r >= h || col < 0 || col >= w)
                       ? 0.0f
                       : static_cast<float>(smap[(int64_t(r) * w + col) * SC + (ty * 3 + tx) * p.C + c]);
          };
          float e[1];
          class_value<1>(load, cy, cx, i, j, e);
          const float v = relu_keep_nan(e[0] + static_cast<float>(bp[c]));
#pragma unroll
          for (int k = 0; k < kChunk; ++k)
            if (k < nk) acc[k] = fmaf(smem[(k0 + k) * p.C + c], v, acc[k]);
        }
        for (int k = 0; k < nk; ++k)
          out[((b * p.T + t) * p.K + k0 + k) * HW + Y * p.W + X] =
              static_cast<T>(smem[p.K * p.C + k0 + k] + acc[k]);
      }
    }
  }
}

template <typename T>
__device__ __forceinline__ void unpack16(const uint4& raw, float* o) {
  constexpr int N = 16 / sizeof(T);
  const T* e = reinterpret_cast<const T*>(&raw);
#pragma unroll
  for (int n = 0; n < N; ++n) o[n] = static_cast<float>(e[n]);
}

// The fast path (FSD's shapes: C = 32, K = 2; sums in base's dtype): 16-byte vectors of channels,
// K accumulators in registers, 32-bit indices within a map. With V > 0 (C = V vectors, known at
// compile time) the pixel's base run stays in registers for all of the thread's steps. The
// accumulation order (per k, c ascending, one fmaf each) is the generic kernel's: the same bits.
template <typename T, int K, int V>
__global__ void fsd_tapsum_decode_vec_kernel(const T* __restrict__ sums, const T* __restrict__ base,
                                             const float* __restrict__ wt,
                                             const float* __restrict__ bias, T* __restrict__ out,
                                             Params p64) {
  constexpr int N = 16 / sizeof(T);  // elements per 16-byte vector
  extern __shared__ float smem[];
  const int C = static_cast<int>(p64.C), H = static_cast<int>(p64.H), W = static_cast<int>(p64.W);
  const int s = static_cast<int>(p64.s), h = static_cast<int>(p64.h), w = static_cast<int>(p64.w);
  const int steps = static_cast<int>(p64.T), per = static_cast<int>(p64.per);
  for (int i = threadIdx.x; i < K * C + K; i += blockDim.x)
    smem[i] = i < K * C ? wt[i] : bias[i - K * C];
  __syncthreads();
  const int HW = H * W, pixels = static_cast<int>(p64.B) * HW, SC = 9 * C;
  const int total = pixels * ((steps + per - 1) / per);
  const int nv = V > 0 ? V : C / N;
  for (int idx = blockIdx.x * blockDim.x + threadIdx.x; idx < total; idx += gridDim.x * blockDim.x) {
    const int g = idx / pixels, pix = idx - g * pixels;
    const int X = pix % W, Y = (pix / W) % H, b = pix / HW;
    const int i = Y / s, j = X / s, cy = phase_class(Y % s, s), cx = phase_class(X % s, s);
    const uint4* bp = reinterpret_cast<const uint4*>(base + static_cast<int64_t>(pix) * C);
    uint4 bkeep[V > 0 ? V : 1];
    if constexpr (V > 0) {
#pragma unroll
      for (int v = 0; v < V; ++v) bkeep[v] = __ldg(bp + v);
    }
    const int t1 = min(steps, (g + 1) * per);
    for (int t = g * per; t < t1; ++t) {
      const T* smap = sums + (b * p64.stride_b + t * p64.stride_t);
      float acc[K];
#pragma unroll
      for (int k = 0; k < K; ++k) acc[k] = 0.0f;
#pragma unroll
      for (int v = 0; v < nv; ++v) {
        const auto load = [&](int ty, int tx, int r, int col, float* o) {
          if (r < 0 || r >= h || col < 0 || col >= w) {
#pragma unroll
            for (int n = 0; n < N; ++n) o[n] = 0.0f;
            return;
          }
          unpack16<T>(__ldg(reinterpret_cast<const uint4*>(smap + (r * w + col) * SC + (ty * 3 + tx) * C) + v), o);
        };
        float e[N], bv[N];
        class_value<N>(load, cy, cx, i, j, e);
        if constexpr (V > 0) unpack16<T>(bkeep[v], bv); else unpack16<T>(__ldg(bp + v), bv);
#pragma unroll
        for (int n = 0; n < N; ++n) {
          const float r = relu_keep_nan(e[n] + bv[n]);
#pragma unroll
          for (int k = 0; k < K; ++k) acc[k] = fmaf(smem[k * C + v * N + n], r, acc[k]);
        }
      }
      T* op = out + static_cast<int64_t>(b * steps + t) * K * HW + Y * W + X;
#pragma unroll
      for (int k = 0; k < K; ++k) op[static_cast<int64_t>(k) * HW] = static_cast<T>(smem[K * C + k] + acc[k]);
    }
  }
}

at::Tensor fsd_tapsum_decode_cuda(const at::Tensor& sums_in, const at::Tensor& base_in,
                                  const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_tapsum_decode_detail::check_inputs(sums_in, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.is_cuda(), "base must be a CUDA tensor here, got ", describe(base_in));
  c10::cuda::CUDAGuard guard(base_in.device());
  const fsd_decode_detail::CornerMaps sm = fsd_decode_detail::corner_maps(sums_in);
  const at::Tensor& sums = sm.maps;
  const at::Tensor base = base_in.contiguous(kCL);
  const at::Tensor wt = weight.to(at::kFloat).contiguous(), bs = bias.to(at::kFloat).contiguous();
  Params p{base.size(0), sums.size(1), base.size(1), weight.size(0), base.size(2), base.size(3),
           sums.size(3), sums.size(4), scale, sm.stride_b, sm.stride_t, 1};
  at::Tensor out = sums_in.dim() == 5 ? at::empty({p.B, p.T, p.K, p.H, p.W}, base.options())
                                      : at::empty({p.B, p.K, p.H, p.W}, base.options());
  if (out.numel() == 0) return out;
  const fsd_cuda::LaunchPlan lp = fsd_cuda::plan_launch("fsd_tapsum_decode", sm, base, out, p.K, p.C);
  p.per = lp.per;
  const int blocks = lp.blocks, threads = lp.threads;
  const size_t smem = lp.smem;
  auto stream = c10::cuda::getCurrentCUDAStream();
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    constexpr int64_t N = 16 / sizeof(T);
    if (lp.vec_ok && p.C % N == 0) {
      const auto vec = [&](auto k_tag) {
        constexpr int K = decltype(k_tag)::value;
        constexpr int V32 = static_cast<int>(32 / N);  // C = 32 (FSD): the base run in registers
        const auto kernel = p.C == 32 ? fsd_tapsum_decode_vec_kernel<T, K, V32>
                                      : fsd_tapsum_decode_vec_kernel<T, K, 0>;
        kernel<<<blocks, threads, smem, stream>>>(
            sums.const_data_ptr<T>(), base.const_data_ptr<T>(), wt.const_data_ptr<float>(),
            bs.const_data_ptr<float>(), out.mutable_data_ptr<T>(), p);
      };
      fsd_cuda::with_vec_k(p.K, vec);
    } else if (sums.scalar_type() == at::kFloat) {
      fsd_tapsum_decode_kernel<T, float><<<blocks, threads, smem, stream>>>(
          sums.const_data_ptr<float>(), base.const_data_ptr<T>(), wt.const_data_ptr<float>(),
          bs.const_data_ptr<float>(), out.mutable_data_ptr<T>(), p);
    } else {
      fsd_tapsum_decode_kernel<T, T><<<blocks, threads, smem, stream>>>(
          sums.const_data_ptr<T>(), base.const_data_ptr<T>(), wt.const_data_ptr<float>(),
          bs.const_data_ptr<float>(), out.mutable_data_ptr<T>(), p);
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (base.scalar_type()) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("fsd_tapsum_decode", &fsd_tapsum_decode_cuda); }

}  // namespace priormotion
