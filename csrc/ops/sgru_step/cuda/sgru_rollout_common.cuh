// SPDX-License-Identifier: Apache-2.0
// What the two fused SGRU rollout kernels share (sgru_rollout_fused.cu: two grid barriers a step;
// sgru_rollout_one_barrier.cu: one): the grid-wide barrier (both are launched cooperatively, so
// every CTA is co-resident and a wait is microseconds) with its acquire poll, which the per-tile
// flags of PRIORMOTION_SGRU_SYNC=neighbors use too, and the launch over the storage dtype and the
// candidate activation.
#pragma once

#include <c10/cuda/CUDAException.h>
#include <c10/util/Exception.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <type_traits>

#include "common/cuda_launch.cuh"
#include "ops/sgru_step/cuda/sgru_rollout_fused.h"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_cuda {

__device__ __forceinline__ uint64_t global_ns() {
  uint64_t t;
  asm volatile("mov.u64 %0, %globaltimer;" : "=l"(t));
  return t;
}

// The calling thread polls *flag (acquire, GPU scope), sleeping sleep_ns between polls, until it
// reaches target. A wait that lasts a minute (a broken invariant, not slowness: compute-sanitizer
// stretches it to milliseconds) traps, which fails the launch with an error instead of hanging
// the process.
__device__ __forceinline__ void wait_at_least(const unsigned* flag, unsigned target, unsigned sleep_ns) {
  const uint64_t start = global_ns();
  for (unsigned polls = 1;; ++polls) {
    unsigned seen;
    asm volatile("ld.acquire.gpu.global.u32 %0, [%1];" : "=r"(seen) : "l"(flag) : "memory");
    if (seen >= target) return;
    __nanosleep(sleep_ns);
    if (polls % 1024 == 0 && global_ns() - start > 60ull * 1000 * 1000 * 1000) __trap();
  }
}

// Every thread waits until all CTAs have arrived `target / gridDim.x` times in all. Writes before
// the barrier are visible to ld.cg reads after it (fence, add, acquire poll, fence).
__device__ __forceinline__ void grid_barrier(unsigned* counter, unsigned target) {
  __syncthreads();
  if (threadIdx.x == 0) {
    __threadfence();
    atomicAdd(counter, 1u);
    wait_at_least(counter, target, 32);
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

// Launches kernel_of(StorageType<T>{}, std::integral_constant<Candidate, kAct>{}) (a kernel
// pointer) for the launch's (dtype, candidate) with cfg, after opting in to its
// cfg.dynamicSmemBytes of shared memory; `who` names the kernel in the error where the device
// cannot give them.
template <typename KernelOf>
void launch_rollout(const cudaLaunchConfig_t& cfg, bool bf16, sgru_step_detail::Candidate act,
                    const FusedRolloutArgs& a, const char* who, KernelOf kernel_of) {
  dispatch_rollout(bf16, act, [&](auto dtype, auto candidate) {
    const auto kernel = kernel_of(dtype, candidate);
    TORCH_CHECK(cuda_launch::try_allow_dynamic_shared_memory(reinterpret_cast<const void*>(kernel),
                                                             static_cast<int>(cfg.dynamicSmemBytes)),
                "sgru_rollout: the ", who, " kernel's shared memory (", cfg.dynamicSmemBytes,
                " bytes) is not available on this device");
    C10_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, a));
  });
}

}  // namespace priormotion::sgru_cuda
