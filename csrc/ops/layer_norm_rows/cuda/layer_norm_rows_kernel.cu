// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of layer_norm_rows: one warp per row (grid-stride over rows), 8 rows per block; rows
// of 32, 64 or 128 elements take layer_norm_rows_vec_kernel (several rows a warp, in registers).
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
#include <cstdint>
#include <type_traits>

#include "common/cuda_launch.cuh"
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

// Rows of C = 32, 64 or 128 with 16-byte aligned x and y: each lane holds 8 consecutive elements of
// a row in registers (one 16-byte access in fp16/bf16, two in float32), C / 8 lanes a row, so a warp
// takes 32 * 8 / C rows at once and moves 512 bytes (fp16) per load instruction where the generic
// kernel moves 64. The same two-pass formula in float32 (mean, then the centred variance of the
// values held in registers); the sums' order differs from the generic kernel's (round-off only).
// Session 15 (H200): the TSA's two LayerNorms over (81920, 64) fp16 rows took 21 us each.
template <typename T, typename Wt, int C>
__global__ void layer_norm_rows_vec_kernel(const T* __restrict__ x, const Wt* __restrict__ w,
                                           const Wt* __restrict__ b, T* __restrict__ y,
                                           int64_t rows, float eps) {
  constexpr int kPer = 8, kLanes = C / kPer, kRows = 32 / kLanes;
  static_assert(C % kPer == 0 && kLanes >= 1 && kLanes <= 32 && 32 % kLanes == 0, "row width");
  struct alignas(16) Chunk {  // 16 bytes (fp16/bf16) or 32 (float32: two 16-byte accesses)
    T v[kPer];
  };
  const int lane = threadIdx.x & 31, sub = lane % kLanes, slot = lane / kLanes;
  const int64_t warp = (blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x) >> 5;
  const int64_t warps = (static_cast<int64_t>(gridDim.x) * blockDim.x) >> 5;
  float wv[kPer], bv[kPer];
#pragma unroll
  for (int k = 0; k < kPer; ++k) {
    wv[k] = static_cast<float>(w[sub * kPer + k]);
    bv[k] = static_cast<float>(b[sub * kPer + k]);
  }
  const float inv_c = 1.0f / static_cast<float>(C);
  for (int64_t r0 = warp * kRows; r0 < rows; r0 += warps * kRows) {  // warp-uniform
    const int64_t r = r0 + slot;
    const bool ok = r < rows;
    float v[kPer];
    if (ok) {
      const Chunk c = *reinterpret_cast<const Chunk*>(x + r * C + sub * kPer);
#pragma unroll
      for (int k = 0; k < kPer; ++k) v[k] = static_cast<float>(c.v[k]);
    } else {
#pragma unroll
      for (int k = 0; k < kPer; ++k) v[k] = 0.0f;
    }
    float s = 0.0f;
#pragma unroll
    for (int k = 0; k < kPer; ++k) s += v[k];
#pragma unroll
    for (int o = kLanes / 2; o > 0; o >>= 1) s += __shfl_xor_sync(0xffffffffu, s, o);
    const float mean = s * inv_c;
    float q = 0.0f;
#pragma unroll
    for (int k = 0; k < kPer; ++k) {
      const float d = v[k] - mean;
      q = fmaf(d, d, q);
    }
#pragma unroll
    for (int o = kLanes / 2; o > 0; o >>= 1) q += __shfl_xor_sync(0xffffffffu, q, o);
    const float rstd = rsqrtf(q * inv_c + eps);
    if (ok) {
      Chunk out;
#pragma unroll
      for (int k = 0; k < kPer; ++k) out.v[k] = static_cast<T>((v[k] - mean) * rstd * wv[k] + bv[k]);
      *reinterpret_cast<Chunk*>(y + r * C + sub * kPer) = out;
    }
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
  const bool vec = (C == 32 || C == 64 || C == 128) &&
                   cuda_launch::is_aligned16(x) && cuda_launch::is_aligned16(y);
  int sms = 0;
  if (vec)
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, x.device().index()));
  const auto launch = [&](auto tag, auto wtag) {
    using T = decltype(tag);
    using Wt = decltype(wtag);
    if (vec) {
      const int64_t per_block = int64_t{kWarpsPerBlock} * (32 * 8 / C);  // rows a block takes at once
      const int vblocks = static_cast<int>(
          std::min<int64_t>((rows + per_block - 1) / per_block, int64_t{sms} * 16));
      const auto go = [&](auto width) {
        layer_norm_rows_vec_kernel<T, Wt, decltype(width)::value><<<vblocks, threads, 0, stream>>>(
            x.const_data_ptr<T>(), w.const_data_ptr<Wt>(), b.const_data_ptr<Wt>(),
            y.mutable_data_ptr<T>(), rows, static_cast<float>(eps));
      };
      if (C == 32) go(std::integral_constant<int, 32>{});
      else if (C == 64) go(std::integral_constant<int, 64>{});
      else go(std::integral_constant<int, 128>{});
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      return;
    }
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
