// SPDX-License-Identifier: Apache-2.0
// M0 of the PriorMotion engine on CUDA (engine/cumulative_motion.h): one thread per (b, c, y, x),
// adjacent threads on adjacent x, so every (t, c) plane is read and written coalesced; a float32
// running sum over t in time order, as ATen's CUDA cumsum (its outer-dimension scan: acc = 0, then
// acc += x_t, written each step), each step also rounded to nearest even into the engine dtype.
// It replaces ATen's four passes (the strided view made contiguous, the float32 conversion, the
// scan, the .to(dtype)): about 38 us of a PriorMotion frame at 256 x 256 on an H200 (session 15).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>

#include "common/check.h"
#include "engine/cumulative_motion.h"

namespace priormotion::engine {
namespace {

struct Geometry {
  int64_t B, T, C, H, W;
  int64_t sb, st, sc, sy, sx;  // inc's strides
};

template <typename TI, typename TO>
__global__ void cumulative_motion_kernel(const TI* __restrict__ in, float* __restrict__ m0f,
                                         TO* __restrict__ m0, Geometry g) {
  const int64_t plane = g.H * g.W, n = g.B * g.C * plane;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t x = i % g.W, y = (i / g.W) % g.H, c = (i / plane) % g.C, b = i / (plane * g.C);
    const TI* p = in + b * g.sb + c * g.sc + y * g.sy + x * g.sx;
    float acc = 0.0f;
    for (int64_t t = 0; t < g.T; ++t) {
      acc += static_cast<float>(p[t * g.st]);
      const int64_t o = ((b * g.T + t) * g.C + c) * plane + y * g.W + x;
      m0f[o] = acc;
      if (m0 != nullptr) m0[o] = static_cast<TO>(acc);
    }
  }
}

}  // namespace

std::pair<at::Tensor, at::Tensor> cumulative_motion_cuda(const at::Tensor& inc, at::ScalarType dtype) {
  TORCH_CHECK(inc.is_cuda() && inc.dim() == 5 && is_float_type(inc.scalar_type()) &&
                  is_float_type(dtype),
              "cumulative_motion_cuda: inc must be a float32/bfloat16/float16 CUDA (B, T, C, H, W) "
              "tensor and dtype a float type, got ", describe(inc), " and ", dtype);
  const c10::cuda::CUDAGuard guard(inc.device());
  at::Tensor m0f = at::empty(inc.sizes(), inc.options().dtype(at::kFloat));
  at::Tensor m0 = dtype == at::kFloat ? m0f : at::empty(inc.sizes(), inc.options().dtype(dtype));
  const Geometry g{inc.size(0), inc.size(1), inc.size(2), inc.size(3), inc.size(4),
                   inc.stride(0), inc.stride(1), inc.stride(2), inc.stride(3), inc.stride(4)};
  const int64_t n = g.B * g.C * g.H * g.W;
  if (n == 0 || g.T == 0) return {m0f, m0};
  constexpr int kThreads = 256;
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, inc.device().index()));
  const int blocks = static_cast<int>(std::min<int64_t>((n + kThreads - 1) / kThreads, sms * 8));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, inc.scalar_type(), "cumulative_motion", [&] {
    using TI = scalar_t;
    const auto go = [&](auto out_tag) {
      using TO = decltype(out_tag);
      TO* out = dtype == at::kFloat ? nullptr : static_cast<TO*>(m0.mutable_data_ptr());
      cumulative_motion_kernel<TI, TO><<<blocks, kThreads, 0, stream>>>(
          inc.const_data_ptr<TI>(), m0f.mutable_data_ptr<float>(), out, g);
    };
    switch (dtype) {
      case at::kBFloat16: go(c10::BFloat16{}); break;
      case at::kHalf: go(c10::Half{}); break;
      default: go(float{}); break;  // m0 is m0f: nothing more to write
    }
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {m0f, m0};
}

}  // namespace priormotion::engine
