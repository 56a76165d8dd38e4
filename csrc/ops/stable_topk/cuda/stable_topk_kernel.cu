// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of stable_topk: one block a row, rows of up to 16,384 values (longer rows: the
// composite, ATen's stable sort).
//
// Each value becomes a 64-bit composite key: its order-preserving 32 bits (NaN lowest, -0.0 as
// +0.0) above the inverted column index, so that larger values come first and equal values lower
// index first, and no two keys are equal. A bitonic sort of the row's keys in shared memory
// (descending, padded to a power of two with zero keys, which sort below every real one) then
// gives exactly the stable order without needing a stable sort. The first k are decoded into
// (value, index). PriorMotion's 4,096 keys a sample: 78 compare-exchange stages of 2 pairs a
// thread, where ATen's stable radix sort of the row took 41.7 us in an H100 frame.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>

#include "common/cuda_launch.cuh"
#include "ops/stable_topk/stable_topk.h"

namespace priormotion {
namespace {

constexpr int kMaxThreads = 1024;

// An order-preserving map of float32 to uint32 (larger value, larger code): NaN 0, below -inf's
// 0x007FFFFF; -0.0 coded as +0.0.
__device__ __forceinline__ uint32_t ordered_bits(float v) {
  if (v != v) return 0u;
  if (v == 0.0f) v = 0.0f;
  const uint32_t b = __float_as_uint(v);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}

__global__ void __launch_bounds__(kMaxThreads)
    stable_topk_kernel(const float* __restrict__ x, int64_t row_stride, int n, int padded, int k,
                       float* __restrict__ values, int64_t* __restrict__ indices) {
  extern __shared__ unsigned long long keys[];  // [padded]
  const float* xr = x + static_cast<int64_t>(blockIdx.x) * row_stride;
  for (int i = threadIdx.x; i < padded; i += blockDim.x)
    keys[i] = i < n ? (static_cast<unsigned long long>(ordered_bits(xr[i])) << 32) |
                          (0xFFFFFFFFu - static_cast<uint32_t>(i))
                    : 0ull;
  __syncthreads();
  // Bitonic sort, descending overall: blocks of `size` with (i & size) == 0 go descending.
  for (int size = 2; size <= padded; size <<= 1) {
    for (int stride = size >> 1; stride > 0; stride >>= 1) {
      for (int t = threadIdx.x; t < padded / 2; t += blockDim.x) {
        const int i = 2 * t - (t & (stride - 1));  // t with a zero bit inserted at log2(stride)
        const int j = i + stride;
        const bool descending = (i & size) == 0;
        const unsigned long long a = keys[i], b = keys[j];
        if ((a < b) == descending) {
          keys[i] = b;
          keys[j] = a;
        }
      }
      __syncthreads();
    }
  }
  const int64_t out = static_cast<int64_t>(blockIdx.x) * k;
  for (int i = threadIdx.x; i < k; i += blockDim.x) {
    const int col = static_cast<int>(0xFFFFFFFFu - static_cast<uint32_t>(keys[i]));
    indices[out + i] = col;
    values[out + i] = xr[col];  // the value as given (-0.0 stays -0.0)
  }
}

std::tuple<at::Tensor, at::Tensor> stable_topk_cuda(const at::Tensor& x_in, int64_t k) {
  stable_topk_detail::check_inputs(x_in, k);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  c10::cuda::CUDAGuard guard(x_in.device());
  const int64_t rows = x_in.size(0), n = x_in.size(1);
  if (n > stable_topk_detail::kMaxKernelColumns) return stable_topk_detail::composite(x_in, k);
  at::Tensor values = at::empty({rows, k}, x_in.options());
  at::Tensor indices = at::empty({rows, k}, x_in.options().dtype(at::kLong));
  if (rows == 0 || k == 0) return {values, indices};
  TORCH_CHECK(rows <= 0x7FFFFFFF, "x must have at most 2^31 - 1 rows here, got ", rows);
  const at::Tensor x = x_in.stride(1) == 1 ? x_in : x_in.contiguous();
  int padded = 1;
  while (padded < n) padded <<= 1;
  const int threads = std::clamp((padded / 2 + 31) / 32 * 32, 32, kMaxThreads);
  const int smem = padded * static_cast<int>(sizeof(unsigned long long));
  const void* kernel = reinterpret_cast<const void*>(stable_topk_kernel);
  cuda_launch::allow_dynamic_shared_memory(
      kernel, static_cast<int>(stable_topk_detail::kMaxKernelColumns * sizeof(unsigned long long)),
      x.device().index());
  stable_topk_kernel<<<static_cast<unsigned>(rows), threads, smem, c10::cuda::getCurrentCUDAStream()>>>(
      x.const_data_ptr<float>(), x.stride(0), static_cast<int>(n), padded, static_cast<int>(k),
      values.mutable_data_ptr<float>(), indices.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {values, indices};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("stable_topk", &stable_topk_cuda); }

}  // namespace priormotion
