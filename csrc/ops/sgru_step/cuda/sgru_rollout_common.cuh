// SPDX-License-Identifier: Apache-2.0
// What the two fused SGRU rollout kernels share (sgru_rollout_fused.cu: two grid barriers a step;
// sgru_rollout_one_barrier.cu: one): the grid-wide barrier (both are launched cooperatively, so
// every CTA is co-resident and a wait is microseconds) on common/cuda_poll.cuh's acquire poll,
// which the per-tile flags of PRIORMOTION_SGRU_SYNC=neighbors use too, and the launch over the
// storage dtype and the candidate activation.
#pragma once

#include <c10/cuda/CUDAException.h>
#include <c10/util/Exception.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <type_traits>

#include "common/cuda_launch.cuh"
#include "common/cuda_poll.cuh"
#include "ops/sgru_step/cuda/sgru_rollout_fused.h"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_cuda {

using cuda_poll::wait_at_least;

// Every thread waits until all CTAs have arrived `target / gridDim.x` times in all. Writes before
// the barrier are visible to ld.cg reads after it (fence, add, acquire poll, fence). `lean` (the
// two-barrier kernel's default; $PRIORMOTION_SGRU_BARRIER=fenced turns it off): the arrival as one
// release reduction and no fence after the poll, whose acquire already orders the reads after it
// (the CTA's other threads through the bar.sync that follows, as the fence's would).
__device__ __forceinline__ void grid_barrier(unsigned* counter, unsigned target, bool lean = false) {
  __syncthreads();
  if (threadIdx.x == 0) {
    if (lean) {
      asm volatile("red.release.gpu.global.add.u32 [%0], 1;" : : "l"(counter) : "memory");
      wait_at_least(counter, target, 32);
    } else {
      __threadfence();
      atomicAdd(counter, 1u);
      wait_at_least(counter, target, 32);
      __threadfence();
    }
  }
  __syncthreads();
}

// The arrival half of grid_barrier, without the wait: the two-barrier kernel's last arrival after
// its last step, so that the counter reaches 2 * steps * gridDim.x and a kernel consuming the steps
// as they finish (fsd_corner_decode_pipelined.h) sees the last one too.
__device__ __forceinline__ void grid_arrive(unsigned* counter) {
  __syncthreads();
  if (threadIdx.x == 0) {
    __threadfence();
    atomicAdd(counter, 1u);
  }
}

// Lets a kernel launched after this one with programmatic stream serialization (cudaLaunchAttribute
// ProgrammaticStreamSerialization) start once every CTA of this grid has run this: with all of the
// cooperative grid resident, the dependent's CTAs can only take what is left of the SMs, and never
// keep a rollout CTA from starting. A no-op without such a dependent, and before sm_90.
__device__ __forceinline__ void allow_dependent_launch() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;" ::: "memory");
#endif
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
