// SPDX-License-Identifier: Apache-2.0
// How a kernel that runs beside a multi-step kernel learns which steps are complete: a counter in
// device memory that the producer raises with release semantics and a fixed amount per step (the
// fused SGRU rollout's grid-barrier counter: 2 * grid a step). The consumer polls it with acquire
// semantics (common/cuda_poll.cuh). Host-side only.
//
// The producer's temporaries (its counter, its scratch, any copy of its inputs) must stay allocated
// until the consumer's launch is on the stream. The caching allocator hands a block freed on a
// stream to the next allocation on that stream, trusting stream order; but the consumer runs
// *beside* the producer, so an output of the consumer that reused the producer's scratch would be
// written while the producer still uses it. `keep` holds them; drop it only after the launch.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

namespace priormotion {

struct StepProgress {
  std::vector<at::Tensor> keep;       // the producer's temporaries, the counter's storage among them
  const unsigned* counter = nullptr;  // nullptr: no producer to wait for (its steps are done)
  unsigned per_step = 0;              // step t (0-based) is complete once *counter >= (t + 1) * per_step
  explicit operator bool() const { return counter != nullptr; }
};

}  // namespace priormotion
