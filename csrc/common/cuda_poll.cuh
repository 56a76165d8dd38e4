// SPDX-License-Identifier: Apache-2.0
// Device-side waiting on a flag in global memory that another CTA, or another kernel running at the
// same time, publishes with release semantics: the SGRU rollout's grid barrier and neighbour flags,
// and the FSD kernel that consumes the rollout's steps while it runs (fsd_corner_decode_pipelined.h).
#pragma once

#include <cstdint>

namespace priormotion::cuda_poll {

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

}  // namespace priormotion::cuda_poll
