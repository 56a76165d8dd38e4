# SPDX-License-Identifier: Apache-2.0
"""conv3x3_fused: a 3x3 convolution (stride 1, padding 1) with its epilogue, rounded once.

x (B, C_in, H, W) float32/bfloat16/float16, weight (C_out, C_in, 3, 3) in x's dtype, bias (C_out,)
any float dtype or None, add (B, C_out, H, W) in x's dtype or None ->

    act(conv2d(x, weight, padding=1) + bias + add)        act = ReLU (NaN kept) if relu else identity

(B, C_out, H, W) channels-last in x's dtype: the products of x and weight summed in float32 (they
are exact there for fp16/bf16), bias and add added in float32, one rounding. The STPN decoder's and
DSpG's 3x3 convolutions with their bias / residual / ReLU.

CUDA, fp16/bf16 with C_in and C_out multiples of 32: one implicit-GEMM kernel on tensor cores
(mma.sync, fp32 accumulators) whose CTAs keep a tile's input halo in shared memory for all 9 taps
(with $PRIORMOTION_CONV3X3_SPLIT=auto, for few tiles and a long C_in, a cluster of CTAs splits
C_in and one adds their float32 sums in a fixed order: the same bits every run); everything else (float32, other channel counts, the CPU) runs the composite: a float32 library
convolution with TF32 off, then the epilogue. The reference below computes the same function in
float64 (the oracle: the kernel differs from it by float32 summation and the final rounding).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

OP = "conv3x3_fused"


def conv3x3_fused_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                            add: torch.Tensor | None = None, relu: bool = False) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle), in float64, rounded once."""
    y = F.conv2d(x.double(), weight.double(), None, padding=1)
    if bias is not None:
        y = y + bias.double().view(1, -1, 1, 1)
    if add is not None:
        y = y + add.double()
    if relu:
        y = torch.relu(y)
    return y.to(x.dtype).contiguous(memory_format=torch.channels_last)


def conv3x3_fused(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                  add: torch.Tensor | None = None, relu: bool = False,
                  backend: str = "auto") -> torch.Tensor:
    """act(conv3x3(x, weight) + bias + add), channels-last (see the module doc)."""
    if _native.use_native(backend, OP, x.device):
        return torch.ops.priormotion.conv3x3_fused(x, weight, bias, add, bool(relu))
    return conv3x3_fused_reference(x, weight, bias, add, relu)


if _native.available():
    @torch.library.register_fake("priormotion::conv3x3_fused")
    def _(x, weight, bias=None, add=None, relu=False):
        torch._check(x.dim() == 4 and weight.dim() == 4, lambda: "x and weight must be 4-D")
        return x.new_empty((x.shape[0], weight.shape[0], x.shape[2], x.shape[3])).contiguous(
            memory_format=torch.channels_last)
