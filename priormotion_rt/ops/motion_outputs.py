# SPDX-License-Identifier: Apache-2.0
"""motion_outputs: a frame's five float32 outputs from its heads, in one pass.

increments   (B, T, 2, H, W)  per-step motion (metres), float64/32/16/bf16, any strides
class_logits (B, C, H, W)     C >= 2; same dtype
state_logits (B, 2, H, W)     same dtype
-> (increments, class_logits, state_logits) as fresh contiguous float32 copies, then
   (displacement, keep_mask) = motion_postprocess of the inputs as given: motion_heads' output order.

The engines end each CUDA frame whose heads are not motion_heads' fused kernel with it: one launch
instead of three casts and motion_postprocess, and inside a captured CUDA graph the launch that
writes a fresh frame's tensors itself (no clones of the graph's buffers after the replay).
"""
from __future__ import annotations

import torch

from priormotion_rt import _native
from priormotion_rt.ops.motion_postprocess import DEFAULT_THRESHOLD, motion_postprocess_reference

OP = "motion_outputs"


def motion_outputs_reference(increments: torch.Tensor, class_logits: torch.Tensor,
                             state_logits: torch.Tensor, threshold: float = DEFAULT_THRESHOLD):
    """The plain PyTorch definition of the op (the test oracle)."""
    disp, keep = motion_postprocess_reference(increments, class_logits, state_logits, threshold)
    return (increments.float().contiguous(), class_logits.float().contiguous(),
            state_logits.float().contiguous(), disp, keep)


def motion_outputs(increments: torch.Tensor, class_logits: torch.Tensor, state_logits: torch.Tensor,
                   threshold: float = DEFAULT_THRESHOLD, backend: str = "auto"):
    """(increments, class_logits, state_logits, displacement, keep_mask), float32 (see module doc)."""
    if _native.use_native(backend, OP, increments.device):
        return torch.ops.priormotion.motion_outputs(increments, class_logits, state_logits,
                                                    float(threshold))
    return motion_outputs_reference(increments, class_logits, state_logits, threshold)


if _native.available():
    @torch.library.register_fake("priormotion::motion_outputs")
    def _(increments, class_logits, state_logits, threshold=DEFAULT_THRESHOLD):
        torch._check(increments.dim() == 5, lambda: "increments must be (B, T, 2, H, W)")
        b, t, _, h, w = increments.shape
        f32 = dict(dtype=torch.float32)
        return (increments.new_empty((b, t, 2, h, w), **f32),
                increments.new_empty(tuple(class_logits.shape), **f32),
                increments.new_empty(tuple(state_logits.shape), **f32),
                increments.new_empty((b, t, 2, h, w), **f32),
                increments.new_empty((b, h, w), dtype=torch.bool))
