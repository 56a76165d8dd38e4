// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of fsd_decode: one thread per output pixel and group of steps (grid-stride), same
// arithmetic as the CPU kernel (fp32 for every dtype, ReLU keeping NaN). The 1x1 weight and bias
// (K*C + K floats) are staged in shared memory once per block. Consecutive threads are consecutive
// X, so the K output planes are written coalesced; each thread reads its pixel's C-run of base once
// and, for each of its steps, the C-run of that step's corners. T steps in one launch instead of T
// launches of a 65k-thread kernel, each with its ramp and tail (PriorMotion: 20 steps, ~4.7 us a
// step on an H200 against a ~2 us memory floor).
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
#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;

struct Params {
  int64_t B, T, C, K, H, W, h1, w1, s;
  int64_t stride_b, stride_t;  // corner map of (b, t): corners + b*stride_b + t*stride_t
  int64_t per;                 // steps per thread: thread group g decodes steps [g*per, g*per + per)
};

template <typename T>
__global__ void fsd_decode_kernel(const T* __restrict__ corners, const T* __restrict__ base,
                                  const float* __restrict__ wt, const float* __restrict__ bias,
                                  T* __restrict__ out, Params p) {
  extern __shared__ float smem[];  // weight (K*C) then bias (K)
  for (int64_t i = threadIdx.x; i < p.K * p.C + p.K; i += blockDim.x)
    smem[i] = i < p.K * p.C ? wt[i] : bias[i - p.K * p.C];
  __syncthreads();
  const float* sw = smem;
  const float* sb = smem + p.K * p.C;
  const int64_t HW = p.H * p.W, pixels = p.B * HW, CS = p.s * p.s * p.C;
  const int64_t groups = (p.T + p.per - 1) / p.per;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < pixels * groups;
       i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t g = i / pixels, pix = i - g * pixels;
    const int64_t X = pix % p.W, Y = (pix / p.W) % p.H, b = pix / HW;
    const int64_t ay = (Y + 1) / p.s, qy = (Y + 1) % p.s, ax = (X + 1) / p.s, qx = (X + 1) % p.s;
    const int64_t coff = (ay * p.w1 + ax) * CS + (qy * p.s + qx) * p.C;
    const T* bp = base + pix * p.C;
    const int64_t t1 = min(p.T, (g + 1) * p.per);
    for (int64_t t = g * p.per; t < t1; ++t) {
      const T* cp = corners + b * p.stride_b + t * p.stride_t + coff;
      for (int64_t k = 0; k < p.K; ++k) {
        float acc = 0.0f;
        for (int64_t c = 0; c < p.C; ++c) {
          const float x = static_cast<float>(cp[c]) + static_cast<float>(bp[c]);
          acc = fmaf(sw[k * p.C + c], (x > 0.0f || x != x) ? x : 0.0f, acc);
        }
        out[((b * p.T + t) * p.K + k) * HW + Y * p.W + X] = static_cast<T>(sb[k] + acc);
      }
    }
  }
}

// The fast path (FSD's shapes: C = 32, K = 2): as above, but the pixel's C-runs of corners and
// base are read as 16-byte vectors, the K accumulators live in registers and the index arithmetic
// is 32-bit (per map; map offsets are 64-bit). With V > 0 (C = V vectors, known at compile time)
// the base run is loaded once into registers for all of the thread's steps; V = 0 reads it again
// per step (from cache). The profile of a PriorMotion frame (H200, bench/results/nvidia-h200.md)
// had the scalar kernel at 20 us a step against a ~2 us memory floor. The accumulation order (per
// output k, c ascending, one fmaf each) is the scalar kernel's, so both give the same bits.
template <typename T, int K, int V>
__global__ void fsd_decode_vec_kernel(const T* __restrict__ corners, const T* __restrict__ base,
                                      const float* __restrict__ wt, const float* __restrict__ bias,
                                      T* __restrict__ out, Params p32) {
  constexpr int N = 16 / sizeof(T);  // elements per 16-byte vector
  extern __shared__ float smem[];
  const int C = static_cast<int>(p32.C), H = static_cast<int>(p32.H), W = static_cast<int>(p32.W);
  const int s = static_cast<int>(p32.s), w1 = static_cast<int>(p32.w1);
  const int steps = static_cast<int>(p32.T), per = static_cast<int>(p32.per);
  for (int i = threadIdx.x; i < K * C + K; i += blockDim.x)
    smem[i] = i < K * C ? wt[i] : bias[i - K * C];
  __syncthreads();
  const int HW = H * W, pixels = static_cast<int>(p32.B) * HW, CS = s * s * C;
  const int total = pixels * ((steps + per - 1) / per);
  const int nv = V > 0 ? V : C / N;
  for (int i = blockIdx.x * blockDim.x + threadIdx.x; i < total; i += gridDim.x * blockDim.x) {
    const int g = i / pixels, pix = i - g * pixels;
    const int X = pix % W, Y = (pix / W) % H, b = pix / HW;
    const int ay = (Y + 1) / s, qy = (Y + 1) % s, ax = (X + 1) / s, qx = (X + 1) % s;
    const int coff = (ay * w1 + ax) * CS + (qy * s + qx) * C;
    const uint4* bp = reinterpret_cast<const uint4*>(base + static_cast<int64_t>(pix) * C);
    uint4 bkeep[V > 0 ? V : 1];
    if constexpr (V > 0) {
#pragma unroll
      for (int v = 0; v < V; ++v) bkeep[v] = __ldg(bp + v);
    }
    const int t1 = min(steps, (g + 1) * per);
    for (int t = g * per; t < t1; ++t) {
      const uint4* cp = reinterpret_cast<const uint4*>(
          corners + (b * p32.stride_b + t * p32.stride_t + coff));
      float acc[K];
#pragma unroll
      for (int k = 0; k < K; ++k) acc[k] = 0.0f;
#pragma unroll
      for (int v = 0; v < nv; ++v) {
        const uint4 cv = __ldg(cp + v);
        uint4 bv;
        if constexpr (V > 0) bv = bkeep[v]; else bv = __ldg(bp + v);
        const T* ce = reinterpret_cast<const T*>(&cv);
        const T* be = reinterpret_cast<const T*>(&bv);
#pragma unroll
        for (int j = 0; j < N; ++j) {
          const float x = static_cast<float>(ce[j]) + static_cast<float>(be[j]);
          const float r = (x > 0.0f || x != x) ? x : 0.0f;
#pragma unroll
          for (int k = 0; k < K; ++k) acc[k] = fmaf(smem[k * C + v * N + j], r, acc[k]);
        }
      }
      T* op = out + static_cast<int64_t>(b * steps + t) * K * HW + Y * W + X;
#pragma unroll
      for (int k = 0; k < K; ++k) op[static_cast<int64_t>(k) * HW] = static_cast<T>(smem[K * C + k] + acc[k]);
    }
  }
}

at::Tensor fsd_decode_cuda(const at::Tensor& corners_in, const at::Tensor& base_in,
                           const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_decode_detail::check_inputs(corners_in, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.is_cuda(), "base must be a CUDA tensor here, got ", describe(base_in));
  c10::cuda::CUDAGuard guard(base_in.device());
  const fsd_decode_detail::CornerMaps cm = fsd_decode_detail::corner_maps(corners_in);
  const at::Tensor& corners = cm.maps;
  const at::Tensor base = base_in.contiguous(kCL);
  const at::Tensor wt = weight.to(at::kFloat).contiguous(), bs = bias.to(at::kFloat).contiguous();
  Params p{base.size(0), corners.size(1), base.size(1), weight.size(0), base.size(2), base.size(3),
           corners.size(3), corners.size(4), scale, cm.stride_b, cm.stride_t, 1};
  at::Tensor out = corners_in.dim() == 5 ? at::empty({p.B, p.T, p.K, p.H, p.W}, base.options())
                                         : at::empty({p.B, p.K, p.H, p.W}, base.options());
  if (out.numel() == 0) return out;
  const fsd_cuda::LaunchPlan lp = fsd_cuda::plan_launch("fsd_decode", cm, base, out, p.K, p.C);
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
        const auto kernel = p.C == 32 ? fsd_decode_vec_kernel<T, K, V32> : fsd_decode_vec_kernel<T, K, 0>;
        kernel<<<blocks, threads, smem, stream>>>(
            corners.const_data_ptr<T>(), base.const_data_ptr<T>(), wt.const_data_ptr<float>(),
            bs.const_data_ptr<float>(), out.mutable_data_ptr<T>(), p);
      };
      fsd_cuda::with_vec_k(p.K, vec);
    } else {
      fsd_decode_kernel<T><<<blocks, threads, smem, stream>>>(
          corners.const_data_ptr<T>(), base.const_data_ptr<T>(), wt.const_data_ptr<float>(),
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

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("fsd_decode", &fsd_decode_cuda); }

}  // namespace priormotion
