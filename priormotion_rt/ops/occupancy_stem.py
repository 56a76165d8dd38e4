# SPDX-License-Identifier: Apache-2.0
"""occupancy_stem: MotionNet's first two convolutions (conv_pre_1 from the occupancy grid, then
conv_pre_2), fused on CUDA.

bev (B, T, H, W, Z) bool/uint8 (nonzero = occupied, Z <= 16); w1 (C1, Z, 3, 3), b1 (C1,) or None;
w2 (C2, C1, 3, 3), b2 (C2,) or None; all float32
-> (B*T, C2, H, W) channels-last in `dtype` (float32/bfloat16/float16)
 = relu(conv2d(x1, round(w2), round(b2), padding=1)), x1 = occupancy_conv(bev, w1, b1, relu=True,
   dtype), i.e. the first layer rounded to `dtype` as the unfused model stores it, and round() =
   rounding to `dtype` (the weights the model runs with in that precision); the second layer's
   sums in at least fp32.

CUDA, fp16/bf16, C1 = C2 = 32 (MotionNet): one kernel that keeps each tile's x1 (with its halo) in
shared memory and runs conv_pre_2 on tensor cores, so the 21 MB x1 map of a frame never goes
through DRAM. Other shapes, float32 and the CPU: occupancy_conv, then the library convolution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops.occupancy_conv import occupancy_conv, occupancy_conv_reference

OP = "occupancy_stem"


def occupancy_stem_reference(bev: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor | None,
                             w2: torch.Tensor, b2: torch.Tensor | None,
                             dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle): x1 and the weights rounded to
    `dtype`, the second convolution in float64, one rounding at the end."""
    x1 = occupancy_conv_reference(bev, w1, b1, True, dtype).double()
    w = w2.to(dtype).double()
    b = None if b2 is None else b2.to(dtype).double()
    y = torch.relu(F.conv2d(x1, w, b, padding=1))
    return y.to(dtype).contiguous(memory_format=torch.channels_last)


def occupancy_stem(bev: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor | None, w2: torch.Tensor,
                   b2: torch.Tensor | None, dtype: torch.dtype = torch.float32,
                   backend: str = "auto") -> torch.Tensor:
    """relu(conv2d(occupancy_conv(bev, w1, b1, True, dtype), w2, b2, padding=1)) (module doc)."""
    if _native.use_native(backend, OP, bev.device):
        return torch.ops.priormotion.occupancy_stem(bev, w1, b1, w2, b2, dtype)
    return occupancy_stem_reference(bev, w1, b1, w2, b2, dtype)


def occupancy_stem_unfused(bev, w1, b1, w2, b2, dtype):
    """The two layers as separate launches (occupancy_conv, then the library convolution): the
    benchmark's and the tests' second baseline."""
    x1 = occupancy_conv(bev, w1, b1, True, dtype, backend="native")
    y = F.conv2d(x1, w2.to(dtype).contiguous(memory_format=torch.channels_last),
                 None if b2 is None else b2.to(dtype), padding=1)
    return torch.relu(y)


if _native.available():
    @torch.library.register_fake("priormotion::occupancy_stem")
    def _(bev, w1, b1, w2, b2, dtype):
        torch._check(bev.dim() == 5, lambda: "bev must be (B, T, H, W, Z)")
        b, t, h, w, _ = bev.shape
        return bev.new_empty((b * t, w2.shape[0], h, w), dtype=dtype).contiguous(
            memory_format=torch.channels_last)
