// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of upsample_concat: one thread per output element of the channels-last result
// (consecutive threads = consecutive channels of one pixel, so reads and writes coalesce within
// each half). Same semantics as the CPU kernel: a copy of low at (y/s, x/s), and the
// NaN-propagating max over the skip's frames taken in fp32 (exact for bf16/fp16 values).
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>

#include "common/cuda_launch.cuh"
#include "ops/upsample_concat/upsample_concat.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;

struct Shape {
  int64_t B, Cl, Cs, h, w, s, frames;
};

template <typename T>
__global__ void upsample_concat_kernel(const T* __restrict__ low, const T* __restrict__ skip,
                                       T* __restrict__ out, Shape p, int64_t total) {
  const int64_t C = p.Cl + p.Cs, W = p.w * p.s, H = p.h * p.s;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < total;
       i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t c = i % C, px = i / C;
    const int64_t x = px % W, y = (px / W) % H, b = px / (W * H);
    if (c < p.Cl) {
      out[i] = low[((b * p.h + y / p.s) * p.w + x / p.s) * p.Cl + c];
      continue;
    }
    const int64_t cs = c - p.Cl, frame_stride = H * W * p.Cs;
    const T* src = skip + ((b * p.frames * H + y) * W + x) * p.Cs + cs;
    float m = static_cast<float>(src[0]);
    for (int64_t t = 1; t < p.frames; ++t) {
      const float v = static_cast<float>(src[t * frame_stride]);
      m = (m != m || m > v) ? m : v;  // torch.amax: NaN wins
    }
    out[i] = static_cast<T>(m);
  }
}

// The fast path (the STPN decoder's shapes: Cl and Cs multiples of 8 halves / 4 floats): one
// thread per 16-byte vector of an output pixel's channels, 32-bit index arithmetic. The kernel
// suite had the scalar kernel at 59.5 us for the 8_1 input (H100), 5.6x its 10.6 us memory floor,
// behind torch.compile's 39 us. Element for element the same operations as the scalar kernel.
template <typename T>
__global__ void upsample_concat_vec_kernel(const T* __restrict__ low, const T* __restrict__ skip,
                                           T* __restrict__ out, Shape p, int total_vectors) {
  constexpr int N = 16 / sizeof(T);
  const int Vl = static_cast<int>(p.Cl) / N, Vs = static_cast<int>(p.Cs) / N, V = Vl + Vs;
  const int s = static_cast<int>(p.s), w = static_cast<int>(p.w), h = static_cast<int>(p.h);
  const int W = w * s, H = h * s, frames = static_cast<int>(p.frames);
  const int64_t frame_stride = static_cast<int64_t>(H) * W * p.Cs;
  for (int i = blockIdx.x * blockDim.x + threadIdx.x; i < total_vectors; i += gridDim.x * blockDim.x) {
    const int v = i % V, px = i / V;
    const int x = px % W, y = (px / W) % H, b = px / (W * H);
    uint4* dst = reinterpret_cast<uint4*>(out) + i;
    if (v < Vl) {
      *dst = __ldg(reinterpret_cast<const uint4*>(low) +
                   (static_cast<int64_t>((b * h + y / s) * w + x / s) * Vl + v));
      continue;
    }
    const uint4* src = reinterpret_cast<const uint4*>(skip) +
                       (static_cast<int64_t>((b * frames * H + y) * W + x) * Vs + (v - Vl));
    const uint4 first = __ldg(src);
    const T* fe = reinterpret_cast<const T*>(&first);
    float m[N];
#pragma unroll
    for (int j = 0; j < N; ++j) m[j] = static_cast<float>(fe[j]);
    for (int t = 1; t < frames; ++t) {
      const uint4 nv = __ldg(src + t * (frame_stride / N));
      const T* ne = reinterpret_cast<const T*>(&nv);
#pragma unroll
      for (int j = 0; j < N; ++j) {
        const float val = static_cast<float>(ne[j]);
        m[j] = (m[j] != m[j] || m[j] > val) ? m[j] : val;  // torch.amax: NaN wins
      }
    }
    uint4 o;
    T* oe = reinterpret_cast<T*>(&o);
#pragma unroll
    for (int j = 0; j < N; ++j) oe[j] = static_cast<T>(m[j]);
    *dst = o;
  }
}

at::Tensor upsample_concat_cuda(const at::Tensor& low_in, const at::Tensor& skip_in,
                                int64_t scale, int64_t skip_frames) {
  upsample_concat_detail::check_inputs(low_in, skip_in, scale, skip_frames);
  TORCH_CHECK(low_in.is_cuda(), "low must be a CUDA tensor here, got ", describe(low_in));
  c10::cuda::CUDAGuard guard(low_in.device());
  const at::Tensor low = low_in.contiguous(kCL), skip = skip_in.contiguous(kCL);
  Shape p{low.size(0), low.size(1), skip.size(1), low.size(2), low.size(3), scale, skip_frames};
  at::Tensor out = at::empty({p.B, p.Cl + p.Cs, p.h * scale, p.w * scale}, low.options(), kCL);
  const int64_t total = out.numel();
  if (total == 0) return out;
  const int threads = 256;
  // Grid-stride loop: enough blocks to fill any current GPU, no device-property query needed.
  const int blocks = static_cast<int>(std::min<int64_t>((total + threads - 1) / threads, 8192));
  auto stream = c10::cuda::getCurrentCUDAStream();
  using cuda_launch::is_aligned16;
  const bool vec_ok = is_aligned16(low) && is_aligned16(skip) && is_aligned16(out) &&
                      std::max({low.numel(), skip.numel(), total}) < (int64_t{1} << 31) &&
                      std::getenv("PRIORMOTION_UPSAMPLE_CONCAT_SCALAR") == nullptr;
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    constexpr int64_t N = 16 / sizeof(T);
    if (vec_ok && p.Cl % N == 0 && p.Cs % N == 0) {
      const int64_t vectors = total / N;
      const int vblocks = static_cast<int>(std::min<int64_t>((vectors + threads - 1) / threads, 8192));
      upsample_concat_vec_kernel<T><<<vblocks, threads, 0, stream>>>(
          low.const_data_ptr<T>(), skip.const_data_ptr<T>(), out.mutable_data_ptr<T>(), p,
          static_cast<int>(vectors));
    } else {
      upsample_concat_kernel<T><<<blocks, threads, 0, stream>>>(
          low.const_data_ptr<T>(), skip.const_data_ptr<T>(), out.mutable_data_ptr<T>(), p, total);
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (low.scalar_type()) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("upsample_concat", &upsample_concat_cuda); }

}  // namespace priormotion
