# SPDX-License-Identifier: Apache-2.0
"""motion_heads: MotionNet's three heads and their post-processing in one op (fused on CUDA).

features (B, F, H, W) float32/bfloat16/float16 (the STPN output; its dtype is the heads' dtype)
w1 (M, F, 3, 3), b1 (M,) or None: the three heads' first convolutions (BN folded), concatenated
w2 (C + 2T + 2, M, 1, 1), b2 or None: their 1x1 convolutions as one block-diagonal 1x1; output
   channels [0, C) class logits, [C, C + 2T) the increments (step t: x, y), then 2 state logits
-> (increments (B, T, 2, H, W), class_logits (B, C, H, W), state_logits (B, 2, H, W),
    displacement (B, T, 2, H, W), keep_mask (B, H, W)), float32 (mask bool), contiguous:
   y = conv1x1(relu(conv3x3(features, w1, b1)), w2, b2) in the features' dtype (weights and
   biases rounded to it, sums in >= fp32, the 3x3 output rounded to it as the unfused heads store
   it), widened to float32, then motion_postprocess(increments, class_logits, state_logits).

CUDA, fp16/bf16, F = 32, M = 96, C + 2T + 2 <= 48 (MotionNet: 5 + 40 + 2): one kernel; the
96-channel map and the logits stay on chip and only the float32 outputs are written. Elsewhere:
the library convolutions, the casts and motion_postprocess, one after the other.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops.motion_postprocess import (DEFAULT_THRESHOLD, motion_postprocess,
                                                   motion_postprocess_reference)

OP = "motion_heads"


def _split(y: torch.Tensor, num_classes: int):
    b, n, h, w = y.shape
    steps = (n - num_classes - 2) // 2
    return (y[:, num_classes:num_classes + 2 * steps].reshape(b, steps, 2, h, w).contiguous(),
            y[:, :num_classes].contiguous(), y[:, num_classes + 2 * steps:].contiguous())


def motion_heads_reference(features, w1, b1, w2, b2, num_classes: int,
                           threshold: float = DEFAULT_THRESHOLD):
    """The plain PyTorch definition of the op (the test oracle): the convolutions in float64 of
    the dtype-rounded weights, the 3x3 output and the logits rounded to the features' dtype."""
    t = features.dtype
    r = (lambda x: None if x is None else x.to(t).double())
    h = torch.relu(F.conv2d(features.double(), r(w1), r(b1), padding=1)).to(t)
    y = F.conv2d(h.double(), r(w2), r(b2)).to(t).float()
    inc, cls, state = _split(y, num_classes)
    disp, keep = motion_postprocess_reference(inc, cls, state, threshold)
    return inc, cls, state, disp, keep


def motion_heads_unfused(features, w1, b1, w2, b2, num_classes: int,
                         threshold: float = DEFAULT_THRESHOLD):
    """The layers as separate launches (library convolutions in the dtype, casts, the native
    motion_postprocess): the benchmark's and the tests' second baseline."""
    t, cl = features.dtype, torch.channels_last
    h = torch.relu(F.conv2d(features, w1.to(t).contiguous(memory_format=cl),
                            None if b1 is None else b1.to(t), padding=1))
    y = F.conv2d(h, w2.to(t).contiguous(memory_format=cl), None if b2 is None else b2.to(t)).float()
    inc, cls, state = _split(y, num_classes)
    disp, keep = motion_postprocess(inc, cls, state, threshold)
    return inc, cls, state, disp, keep


def motion_heads(features, w1, b1, w2, b2, num_classes: int, threshold: float = DEFAULT_THRESHOLD,
                 backend: str = "auto"):
    """MotionNet's heads + post-processing (see module doc)."""
    if _native.use_native(backend, OP, features.device):
        return torch.ops.priormotion.motion_heads(features, w1, b1, w2, b2, int(num_classes),
                                                  float(threshold))
    return motion_heads_reference(features, w1, b1, w2, b2, num_classes, threshold)


if _native.available():
    @torch.library.register_fake("priormotion::motion_heads")
    def _(features, w1, b1, w2, b2, num_classes, threshold=DEFAULT_THRESHOLD):
        b, _, h, w = features.shape
        steps = (w2.shape[0] - num_classes - 2) // 2
        f = dict(dtype=torch.float32)
        return (features.new_empty((b, steps, 2, h, w), **f),
                features.new_empty((b, num_classes, h, w), **f),
                features.new_empty((b, 2, h, w), **f), features.new_empty((b, steps, 2, h, w), **f),
                features.new_empty((b, h, w), dtype=torch.bool))
