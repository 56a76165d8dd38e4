// SPDX-License-Identifier: Apache-2.0
// DSpG's split of the prior into its two bodies' inputs in one pass (engine/dspg_split.h). One
// thread per 8 channels of a pixel: a 16-byte load of prior (32 bytes in float32), one value of p
// (broadcast over the pixel's channels), two 16-byte stores.
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <algorithm>
#include <cstdint>

#include "common/check.h"
#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "engine/dspg_split.h"

namespace priormotion::engine {
namespace {

constexpr int kVec = 8;  // channels a thread

using cuda_mma::from_float;
using cuda_mma::to_float;

// 8 elements of T as one aligned unit (16 bytes, 32 in float32).
template <typename T>
struct alignas(16) Pack {
  T v[kVec];
};

template <typename T>
__global__ void dspg_split_kernel(const T* __restrict__ prior, const T* __restrict__ p,
                                  T* __restrict__ dyn, T* __restrict__ sta, int64_t pixels,
                                  int64_t groups) {
  const int64_t n = pixels * groups;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t pix = i / groups;
    const Pack<T> x = reinterpret_cast<const Pack<T>*>(prior)[i];
    const float pm = to_float(p[pix]);
    // ATen's rsub(p, 1) = 1 + (-1) * p in float32, rounded to T; then the product is of T values.
    const float ps = to_float(from_float<T>(__fsub_rn(1.0f, pm)));
    Pack<T> d, s;
#pragma unroll
    for (int k = 0; k < kVec; ++k) {
      const float xv = to_float(x.v[k]);
      d.v[k] = from_float<T>(__fmul_rn(xv, pm));
      s.v[k] = from_float<T>(__fmul_rn(xv, ps));
    }
    reinterpret_cast<Pack<T>*>(dyn)[i] = d;
    reinterpret_cast<Pack<T>*>(sta)[i] = s;
  }
}

}  // namespace

bool dspg_split_cuda_applies(const at::Tensor& prior, const at::Tensor& p) {
  const at::ScalarType dt = prior.scalar_type();
  return prior.is_cuda() && p.device() == prior.device() && p.scalar_type() == dt &&
         (dt == at::kFloat || dt == at::kHalf || dt == at::kBFloat16) && prior.dim() == 4 &&
         p.dim() == 4 && p.size(0) == prior.size(0) && p.size(1) == 1 &&
         p.size(2) == prior.size(2) && p.size(3) == prior.size(3) && prior.size(1) % kVec == 0 &&
         prior.is_contiguous(at::MemoryFormat::ChannelsLast) && p.is_contiguous() &&
         cuda_launch::is_aligned16(prior);
}

std::pair<at::Tensor, at::Tensor> dspg_split_cuda(const at::Tensor& prior, const at::Tensor& p) {
  TORCH_CHECK(dspg_split_cuda_applies(prior, p),
              "dspg_split_cuda: prior must be a dense channels-last CUDA (B, C, h, w) map with C a "
              "multiple of 8 and p a contiguous (B, 1, h, w) map of its dtype and device, got ",
              describe(prior), " and ", describe(p));
  const c10::cuda::CUDAGuard guard(prior.device());
  const auto opts = prior.options().memory_format(at::MemoryFormat::ChannelsLast);
  at::Tensor dyn = at::empty(prior.sizes(), opts), sta = at::empty(prior.sizes(), opts);
  const int64_t pixels = prior.size(0) * prior.size(2) * prior.size(3);
  const int64_t groups = prior.size(1) / kVec, n = pixels * groups;
  if (n == 0) return {dyn, sta};
  constexpr int kThreads = 256;
  const int blocks = static_cast<int>(std::min<int64_t>((n + kThreads - 1) / kThreads, 65535));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const auto go = [&](auto tag) {
    using T = decltype(tag);
    dspg_split_kernel<T><<<blocks, kThreads, 0, stream>>>(
        static_cast<const T*>(prior.const_data_ptr()), static_cast<const T*>(p.const_data_ptr()),
        static_cast<T*>(dyn.mutable_data_ptr()), static_cast<T*>(sta.mutable_data_ptr()), pixels,
        groups);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (prior.scalar_type()) {
    case at::kFloat: go(float{}); break;
    case at::kHalf: go(__half{}); break;
    default: go(__nv_bfloat16{}); break;  // dspg_split_cuda_applies admits these three
  }
  return {dyn, sta};
}

}  // namespace priormotion::engine
