// SPDX-License-Identifier: Apache-2.0
// sgru_rollout on CUDA from its step-invariant terms: what the op computes after its two Z0
// convolutions. The PriorMotion engine calls it with terms from its own prepacked convolution (both
// Z0 halves as one conv of Z0 to 3 * hid channels with the biases fused, and the h halves of the
// weights laid out once at load), instead of the op slicing and re-laying out the weights and
// running two convs and two bias adds every frame: ~9 launches ahead of the rollout on the frame's
// critical path. Not an op: the op (sgru_step.h) stays the interface and the tests' reference.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/string_view.h>

#include <cstdint>

#include "common/step_progress.h"

namespace priormotion::sgru_cuda {

// h0 (B, hid, H, W); gate_z (B, 2*hid, H, W) = conv3x3(Z0, gate_weight[:, :latent]) + gate_bias;
// cand_z (B, hid, H, W) = conv3x3(Z0, cand_weight[:, :latent]) + cand_bias; gate_weight_h
// (2*hid, hid, 3, 3) = gate_weight[:, latent:], cand_weight_h (hid, hid, 3, 3) = cand_weight[:, latent:].
// All CUDA tensors of h0's dtype on its device. Returns sgru_rollout's (B, steps, hid, H, W), a
// permuted (steps, B, H, W, hid) buffer. The z terms may be channel slices of one channels-last
// map (read in place by the fused kernel); anything else is made channels-last dense first.
// With `progress`: where the two-barrier fused kernel ran (the default on sm_80+ at hid 64,
// fp16/bf16), its step counter, for a kernel launched next on the stream to consume the steps
// while the rollout runs (fsd_corner_decode_pipelined.h); left empty elsewhere (the steps are
// complete when the next kernel on the stream starts).
at::Tensor sgru_rollout_from_terms_cuda(const at::Tensor& h0, const at::Tensor& gate_z,
                                        const at::Tensor& cand_z, const at::Tensor& gate_weight_h,
                                        const at::Tensor& cand_weight_h, int64_t steps,
                                        c10::string_view candidate, StepProgress* progress = nullptr);

}  // namespace priormotion::sgru_cuda
