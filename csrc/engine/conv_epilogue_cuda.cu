// SPDX-License-Identifier: Apache-2.0
// The one-pass conv epilogue (engine/conv_epilogue.h): y viewed as rows of C channels; a thread
// takes 16 bytes of a row (8 fp16/bf16 or 4 float32 elements) where C is a multiple of that and
// y and add are 16-byte aligned, else one element. Same operations and roundings as ATen's y.add_(bias),
// y.add_(add), y.relu_(): each sum in float32, rounded to y's dtype after each step.
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cstdint>
#include <type_traits>

#include "common/cuda_launch.cuh"
#include "engine/conv_epilogue.h"

namespace priormotion::engine {
namespace {

template <typename T>
__device__ __forceinline__ T step(T y, const T* bias, const T* add, int64_t c, int64_t i, bool relu) {
  float v = static_cast<float>(y);
  if (bias) v = static_cast<float>(static_cast<T>(v + static_cast<float>(bias[c])));
  if (add) v = static_cast<float>(static_cast<T>(v + static_cast<float>(add[i])));
  if (relu && !(v >= 0.0f) && !isnan(v)) v = 0.0f;  // ATen's relu: clamp_min(0), NaN kept
  return static_cast<T>(v);
}

// kVec elements as one 16-byte access (kVec * sizeof(T) == 16) or one element (kVec == 1).
template <typename T, int kVec>
struct alignas(sizeof(T) * kVec) Pack {
  T v[kVec];
};

template <typename T, int kVec>
__global__ void conv_epilogue_kernel(T* __restrict__ y, const T* __restrict__ bias,
                                     const T* __restrict__ add, int64_t n, int64_t channels,
                                     bool relu) {
  const int64_t groups = n / kVec;
  for (int64_t g = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; g < groups;
       g += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t i0 = g * kVec, c0 = i0 % channels;  // kVec divides channels: one row
    Pack<T, kVec> p = reinterpret_cast<const Pack<T, kVec>*>(y)[g];
#pragma unroll
    for (int k = 0; k < kVec; ++k) p.v[k] = step(p.v[k], bias, add, c0 + k, i0 + k, relu);
    reinterpret_cast<Pack<T, kVec>*>(y)[g] = p;
  }
}

// Whether x is dense with channels (dim 1) innermost: the (rows, C) view of its memory.
bool channels_innermost(const at::Tensor& x) {
  if (x.dim() == 4) return x.is_contiguous(at::MemoryFormat::ChannelsLast);
  if (x.dim() == 5) return x.is_contiguous(at::MemoryFormat::ChannelsLast3d);
  return false;
}

}  // namespace

bool conv_epilogue_cuda(at::Tensor& y, const std::optional<at::Tensor>& bias,
                        const std::optional<at::Tensor>& add, bool relu) {
  const at::ScalarType dt = y.scalar_type();
  if (!y.is_cuda() || !(dt == at::kFloat || dt == at::kHalf || dt == at::kBFloat16) ||
      !channels_innermost(y) || y.numel() == 0)
    return false;
  const int64_t channels = y.size(1);
  if (bias && !(bias->scalar_type() == dt && bias->is_contiguous() && bias->numel() == channels &&
                bias->device() == y.device()))
    return false;
  if (add && !(add->scalar_type() == dt && add->sizes() == y.sizes() &&
               add->strides() == y.strides() && add->device() == y.device()))
    return false;
  const c10::cuda::CUDAGuard guard(y.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t n = y.numel();
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, y.device().index()));
  constexpr int kThreads = 256;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dt, "conv_epilogue", [&] {
    constexpr int kWide = 16 / sizeof(scalar_t);
    const auto launch = [&](auto vec) {
      constexpr int kVec = decltype(vec)::value;
      const int64_t groups = n / kVec;
      const int blocks = static_cast<int>(std::max<int64_t>(
          1, std::min<int64_t>((groups + kThreads - 1) / kThreads, int64_t{sms} * 16)));
      conv_epilogue_kernel<scalar_t, kVec><<<blocks, kThreads, 0, stream>>>(
          y.mutable_data_ptr<scalar_t>(), bias ? bias->const_data_ptr<scalar_t>() : nullptr,
          add ? add->const_data_ptr<scalar_t>() : nullptr, n, channels, relu);
    };
    if (channels % kWide == 0 && cuda_launch::is_aligned16(y) && (!add || cuda_launch::is_aligned16(*add)))
      launch(std::integral_constant<int, kWide>{});
    else
      launch(std::integral_constant<int, 1>{});
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return true;
}

}  // namespace priormotion::engine
