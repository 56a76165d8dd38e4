// SPDX-License-Identifier: Apache-2.0
// What the two fused SGRU rollout kernels share (sgru_rollout_fused.cu: two grid barriers a step;
// sgru_rollout_one_barrier.cu: one): the grid-wide barrier (both are launched cooperatively, so
// every CTA is co-resident and a wait is microseconds) and the dispatch of a launch over the
// storage dtype and the candidate activation.
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>
#include <type_traits>

#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_cuda {

__device__ __forceinline__ uint64_t global_ns() {
  uint64_t t;
  asm volatile("mov.u64 %0, %globaltimer;" : "=l"(t));
  return t;
}

// Every thread waits until all CTAs have arrived `target / gridDim.x` times in all. Writes before
// the barrier are visible to ld.cg reads after it (fence, add, acquire poll, fence). A wait that
// lasts a minute (a broken invariant, not slowness: compute-sanitizer stretches it to
// milliseconds) traps, which fails the launch with an error instead of hanging the process.
__device__ __forceinline__ void grid_barrier(unsigned* counter, unsigned target) {
  __syncthreads();
  if (threadIdx.x == 0) {
    __threadfence();
    atomicAdd(counter, 1u);
    const uint64_t start = global_ns();
    for (unsigned polls = 1;; ++polls) {
      unsigned seen;
      asm volatile("ld.acquire.gpu.global.u32 %0, [%1];" : "=r"(seen) : "l"(counter) : "memory");
      if (seen >= target) break;
      __nanosleep(32);
      if (polls % 1024 == 0 && global_ns() - start > 60ull * 1000 * 1000 * 1000) __trap();
    }
    __threadfence();
  }
  __syncthreads();
}

template <typename T>
struct StorageType {
  using type = T;
};

// f(StorageType<T>{}, std::integral_constant<Candidate, kAct>{}) for the launch's (dtype, candidate):
// fp16 or bf16, tanh or relu.
template <typename F>
void dispatch_rollout(bool bf16, sgru_step_detail::Candidate act, F&& f) {
  using sgru_step_detail::Candidate;
  using Tanh = std::integral_constant<Candidate, Candidate::kTanh>;
  using Relu = std::integral_constant<Candidate, Candidate::kRelu>;
  if (bf16) {
    act == Candidate::kTanh ? f(StorageType<__nv_bfloat16>{}, Tanh{}) : f(StorageType<__nv_bfloat16>{}, Relu{});
  } else {
    act == Candidate::kTanh ? f(StorageType<__half>{}, Tanh{}) : f(StorageType<__half>{}, Relu{});
  }
}

}  // namespace priormotion::sgru_cuda
