// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of motion_postprocess: one thread per cell; adjacent threads take adjacent cells of a
// row, so every one of the T*2 increment planes is read coalesced. Same float64 accumulation and
// decision rules as the CPU kernel (bit-exact with it).
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include "ops/motion_postprocess/motion_postprocess.h"

namespace priormotion {
namespace {

using motion_postprocess_detail::Params;

template <typename T>
__device__ __forceinline__ int64_t argmax_strided(const T* p, int64_t n, int64_t stride) {
  using acc_t = at::opmath_type<T>;
  int64_t best = 0;
  acc_t bv = static_cast<acc_t>(p[0]);
  for (int64_t i = 1; i < n && !isnan(bv); ++i) {
    const acc_t v = static_cast<acc_t>(p[i * stride]);
    if (v > bv || isnan(v)) {
      bv = v;
      best = i;
    }
  }
  return best;
}

// inc (B, T, 2, H, W), cls (B, C, H, W), st (B, 2, H, W) strided -> out (B, T, 2, H, W) float32
// contiguous, keep (B, H, W). Grid-stride over the B*H*W cells.
template <typename TI>
__global__ void motion_postprocess_kernel(Params p, const TI* __restrict__ inc,
                                          const TI* __restrict__ cls, const TI* __restrict__ st,
                                          float* __restrict__ out, bool* __restrict__ keep) {
  const int64_t cells = p.B * p.H * p.W;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < cells;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t w = i % p.W, h = (i / p.W) % p.H, b = i / (p.W * p.H);
    const TI* ib = inc + b * p.inc_s[0] + h * p.inc_s[3] + w * p.inc_s[4];
    double dx = 0.0, dy = 0.0;
    for (int64_t t = 0; t < p.T; ++t) {
      dx += static_cast<double>(ib[t * p.inc_s[1]]);
      dy += static_cast<double>(ib[t * p.inc_s[1] + p.inc_s[2]]);
    }
    // NB: __dsqrt_rn and no FMA contraction (--fmad=false is not global, so spell it out) keep
    // the norm bit-identical to the CPU kernel's std::sqrt(dx * dx + dy * dy).
    const double n2 = __dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy));
    const bool kept =
        __dsqrt_rn(n2) > p.threshold &&
        argmax_strided(st + b * p.st_s[0] + h * p.st_s[2] + w * p.st_s[3], 2, p.st_s[1]) == 1 &&
        argmax_strided(cls + b * p.cls_s[0] + h * p.cls_s[2] + w * p.cls_s[3], p.C, p.cls_s[1]) != 0;
    keep[i] = kept;
    float* ob = out + b * p.T * 2 * p.H * p.W + h * p.W + w;
    const int64_t plane = p.H * p.W;
    dx = dy = 0.0;
    for (int64_t t = 0; t < p.T; ++t) {
      dx += static_cast<double>(ib[t * p.inc_s[1]]);
      dy += static_cast<double>(ib[t * p.inc_s[1] + p.inc_s[2]]);
      ob[(2 * t) * plane] = kept ? static_cast<float>(dx) : 0.0f;
      ob[(2 * t + 1) * plane] = kept ? static_cast<float>(dy) : 0.0f;
    }
  }
}

std::tuple<at::Tensor, at::Tensor> motion_postprocess_cuda(const at::Tensor& inc,
                                                           const at::Tensor& cls,
                                                           const at::Tensor& state,
                                                           double threshold) {
  motion_postprocess_detail::check_inputs(inc, cls, state, threshold);
  TORCH_CHECK(inc.is_cuda(), "increments must be a CUDA tensor here, got ", describe(inc));
  const c10::cuda::CUDAGuard guard(inc.device());
  const Params p = motion_postprocess_detail::params_of(inc, cls, state, threshold);
  auto out = at::empty({p.B, p.T, 2, p.H, p.W}, inc.options().dtype(at::kFloat));
  auto keep = at::empty({p.B, p.H, p.W}, inc.options().dtype(at::kBool));
  const int64_t cells = p.B * p.H * p.W;
  if (cells == 0) return {out, keep};
  constexpr int kThreads = 256;
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, inc.device().index()));
  const int blocks = static_cast<int>(std::min<int64_t>((cells + kThreads - 1) / kThreads, sms * 8));
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, inc.scalar_type(), "motion_postprocess",
                                  [&] {
                                    motion_postprocess_kernel<scalar_t><<<blocks, kThreads, 0, stream>>>(
                                        p, inc.const_data_ptr<scalar_t>(),
                                        cls.const_data_ptr<scalar_t>(),
                                        state.const_data_ptr<scalar_t>(),
                                        out.mutable_data_ptr<float>(), keep.mutable_data_ptr<bool>());
                                  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {out, keep};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("motion_postprocess", &motion_postprocess_cuda);
}

}  // namespace priormotion
