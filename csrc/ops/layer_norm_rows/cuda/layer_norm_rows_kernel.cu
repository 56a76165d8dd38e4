// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of layer_norm_rows: one warp per row (grid-stride over rows), 8 rows per block.
// PriorMotion's rows are short (C = 64: two elements a lane), so a block per row, as ATen's
// kernel does, spends its time scheduling blocks, not moving bytes. Two passes over the row for
// the mean and the centred variance (the row stays in L1 between them), float32 throughout,
// one rounding to x's dtype at the store. NaN/inf propagate as in the float32 formula.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>

#include "ops/layer_norm_rows/layer_norm_rows.h"

namespace priormotion {
namespace {

constexpr int kWarpsPerBlock = 8;

__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

template <typename T, typename Wt>
__global__ void layer_norm_rows_kernel(const T* __restrict__ x, const Wt* __restrict__ w,
                                       const Wt* __restrict__ b, T* __restrict__ y, int64_t rows,
                                       int C, float eps) {
  const int lane = threadIdx.x & 31;
  const int64_t first = (blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x) >> 5;
  const int64_t stride = (static_cast<int64_t>(gridDim.x) * blockDim.x) >> 5;
  const float inv_c = 1.0f / static_cast<float>(C);
  for (int64_t r = first; r < rows; r += stride) {  // warp-uniform: every lane takes each row
    const T* xr = x + r * C;
    T* yr = y + r * C;
    float s = 0.0f;
    for (int c = lane; c < C; c += 32) s += static_cast<float>(xr[c]);
    const float mean = warp_sum(s) * inv_c;
    float v = 0.0f;
    for (int c = lane; c < C; c += 32) {
      const float d = static_cast<float>(xr[c]) - mean;
      v = fmaf(d, d, v);
    }
    const float rstd = rsqrtf(warp_sum(v) * inv_c + eps);
    for (int c = lane; c < C; c += 32)
      yr[c] = static_cast<T>((static_cast<float>(xr[c]) - mean) * rstd * static_cast<float>(w[c]) +
                             static_cast<float>(b[c]));
  }
}

at::Tensor layer_norm_rows_cuda(const at::Tensor& x_in, const at::Tensor& weight_in,
                                const at::Tensor& bias_in, double eps) {
  layer_norm_rows_detail::check_inputs(x_in, weight_in, bias_in, eps);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  TORCH_CHECK(x_in.size(-1) <= (int64_t{1} << 30), "x's rows must have at most 2^30 elements, got ",
              x_in.size(-1));
  c10::cuda::CUDAGuard guard(x_in.device());
  const at::Tensor x = x_in.contiguous();
  const auto wb = layer_norm_rows_detail::kernel_weights(x, weight_in, bias_in);
  const at::Tensor &w = wb.first, &b = wb.second;
  const bool same = w.scalar_type() == x.scalar_type();
  at::Tensor y = at::empty(x.sizes(), x.options());
  const int64_t C = x.size(-1), rows = x.numel() / C;
  if (rows == 0) return y;
  const int threads = 32 * kWarpsPerBlock;
  const int blocks = static_cast<int>(std::min<int64_t>((rows + kWarpsPerBlock - 1) / kWarpsPerBlock, 65536));
  auto stream = c10::cuda::getCurrentCUDAStream();
  const auto launch = [&](auto tag, auto wtag) {
    using T = decltype(tag);
    using Wt = decltype(wtag);
    layer_norm_rows_kernel<T, Wt><<<blocks, threads, 0, stream>>>(
        x.const_data_ptr<T>(), w.const_data_ptr<Wt>(), b.const_data_ptr<Wt>(),
        y.mutable_data_ptr<T>(), rows, static_cast<int>(C), static_cast<float>(eps));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (x.scalar_type()) {
    case at::kFloat: launch(float{}, float{}); break;
    case at::kBFloat16:
      same ? launch(c10::BFloat16{}, c10::BFloat16{}) : launch(c10::BFloat16{}, float{});
      break;
    default:  // the check admits float32, bfloat16 and float16 only
      same ? launch(c10::Half{}, c10::Half{}) : launch(c10::Half{}, float{});
      break;
  }
  return y;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("layer_norm_rows", &layer_norm_rows_cuda); }

}  // namespace priormotion
