// SPDX-License-Identifier: Apache-2.0
// fsd_corner_decode beside the kernel that writes its hidden maps: the PriorMotion engine's FSD
// while the SGRU rollout is still running ($PRIORMOTION_FSD_PIPELINED=1). Not an op: the op
// (fsd_corner_decode.h) stays the interface and the tests' reference; this is its CUDA kernel
// launched differently, with the same bits.
//
// The rollout is latency-bound (its two grid barriers a step; 1 CTA of 8 warps an SM), so most of
// each SM's issue slots, registers and shared memory idle for its ~220 us, while the FSD (~90 us of
// tensor-core GEMM and decode) waited for it to end. Here the FSD kernel is launched right after the
// rollout on the same stream with programmatic stream serialization: it may start once every
// rollout CTA has run griddepcontrol.launch_dependents, i.e. with the whole cooperative grid
// resident, so its blocks only take what the rollout leaves of each SM and can never keep a rollout
// CTA from starting (no deadlock). Each block then waits on the rollout's step counter until its
// step is complete, and reads the hidden maps through L2.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

#include "common/step_progress.h"

namespace priormotion::fsd_cuda {

// fsd_corner_decode(hidden, corner_weight, base, weight, bias, scale) where `hidden` (B, T, 64, h, w)
// is being written by the kernel just launched on the current stream, step t complete once
// progress says so. Without progress, or where the tensor-core path does not apply, it is the op's
// launch (after the producer). The result equals the op's bit for bit.
at::Tensor fsd_corner_decode_pipelined(const at::Tensor& hidden, const at::Tensor& corner_weight,
                                       const at::Tensor& base, const at::Tensor& weight,
                                       const at::Tensor& bias, int64_t scale,
                                       const StepProgress& progress);

}  // namespace priormotion::fsd_cuda
