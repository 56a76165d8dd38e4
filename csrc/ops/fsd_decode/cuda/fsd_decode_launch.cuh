// SPDX-License-Identifier: Apache-2.0
// The launch plan shared by the CUDA kernels of fsd_decode and fsd_tapsum_decode: both run one
// thread per output pixel and group of steps over the same (B, T, ...) maps layout
// (fsd_decode_detail::CornerMaps), stage the 1x1 weight and bias in shared memory, and have a
// 16-byte-vector kernel for maps in base's dtype with K <= 4 accumulators in registers.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <type_traits>

#include "common/cuda_launch.cuh"
#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion::fsd_cuda {

struct LaunchPlan {
  int64_t per;            // steps per thread: thread group g decodes steps [g*per, g*per + per)
  int64_t threads_total;  // pixels x thread groups
  int threads, blocks;    // grid-stride launch of at most 4096 blocks
  size_t smem;            // the 1x1 weight and bias, (K*C + K) floats
  bool vec_ok;            // the vector kernel applies (the caller adds C % (16 / element size) == 0)
};

// Steps per thread: enough threads for about two waves of resident threads on this GPU (the
// per-thread loop over steps is serial memory latency), but each base run shared by as many steps
// as that allows.
inline int64_t steps_per_thread(int64_t pixels, int64_t T) {
  const int64_t resident = int64_t{2048} * at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
  const int64_t groups = std::clamp<int64_t>((2 * resident + pixels - 1) / std::max<int64_t>(pixels, 1), 1, T);
  return (T + groups - 1) / groups;
}

// maps: the (B, T, SC, h, w) maps of `cm`; base channels-last; out the op's output; K, C the 1x1's
// shape. The vector path needs maps in base's dtype, 16-byte aligned maps, base and map strides,
// K in {1, 2, 3, 4}, and 32-bit indices within a map and over the threads;
// $PRIORMOTION_FSD_DECODE_SCALAR forces the generic kernel. `op` names the op in the error.
inline LaunchPlan plan_launch(const char* op, const fsd_decode_detail::CornerMaps& cm,
                              const at::Tensor& base, const at::Tensor& out, int64_t K, int64_t C) {
  const at::Tensor& maps = cm.maps;
  LaunchPlan lp{};
  lp.smem = static_cast<size_t>(K * C + K) * sizeof(float);
  TORCH_CHECK(lp.smem <= 48 * 1024, op, ": weight (K, C) = (", K, ", ", C,
              ") exceeds the 48 KiB shared-memory stage of the CUDA kernel");
  const int64_t pixels = base.size(0) * base.size(2) * base.size(3), T = maps.size(1);
  lp.per = steps_per_thread(pixels, T);
  lp.threads_total = pixels * ((T + lp.per - 1) / lp.per);
  lp.threads = 256;
  lp.blocks = static_cast<int>(std::min<int64_t>((lp.threads_total + lp.threads - 1) / lp.threads, 4096));
  const int64_t map = maps.size(2) * maps.size(3) * maps.size(4);
  const int64_t big = std::max({map, base.numel(), out.numel(), lp.threads_total});
  const auto elem = static_cast<int64_t>(maps.element_size());
  const bool strides_aligned = (cm.stride_b * elem) % 16 == 0 && (cm.stride_t * elem) % 16 == 0;
  lp.vec_ok = maps.scalar_type() == base.scalar_type() && cuda_launch::is_aligned16(maps) && cuda_launch::is_aligned16(base) &&
              strides_aligned && K >= 1 && K <= 4 && big < (int64_t{1} << 31) - (int64_t{1} << 21) &&
              std::getenv("PRIORMOTION_FSD_DECODE_SCALAR") == nullptr;
  return lp;
}

// f(std::integral_constant<int, K>{}) for K in 1..4 (the vector kernels' accumulator count).
template <typename F>
void with_vec_k(int64_t K, F&& f) {
  switch (K) {
    case 1: f(std::integral_constant<int, 1>{}); break;
    case 2: f(std::integral_constant<int, 2>{}); break;
    case 3: f(std::integral_constant<int, 3>{}); break;
    default: f(std::integral_constant<int, 4>{}); break;
  }
}

}  // namespace priormotion::fsd_cuda
