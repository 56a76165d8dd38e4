# SPDX-License-Identifier: Apache-2.0
"""layer_norm_rows: LayerNorm over the last dimension, in float32, rounded once to x's dtype.

x (..., C) float32/bfloat16/float16; weight, bias (C,) float32 or x's dtype; eps >= 0
-> (x - mean) / sqrt(var + eps) * weight + bias (biased variance over the C values), computed in
   float32 and rounded to x's dtype; x's shape, contiguous. NaN/inf propagate as in that formula.

PriorMotion's token blocks (TSA over N * T = 81,920 rows of C = 64 at 256 x 256, Swin and PCA
blocks) normalise short rows; ATen's CUDA LayerNorm gives each row a thread block and spent 27 us a
call in the H200 profile (bench/results/nvidia-h200.md). The CUDA kernel gives each row a warp.
On the CPU (AVX-512, C <= 256) a row is held in registers (ATen's CPU LayerNorm took 2-3x as
long on these rows); otherwise the op is ATen's LayerNorm on the float32 copy.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

OP = "layer_norm_rows"
_KERNEL_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def layer_norm_rows_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                              eps: float = 1e-5) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle)."""
    y = F.layer_norm(x.float(), (x.shape[-1],), weight.float(), bias.float(), eps)
    return y.to(x.dtype).contiguous()


def layer_norm_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5,
                    backend: str = "auto") -> torch.Tensor:
    """LayerNorm over the last dimension (see module doc)."""
    if backend == "auto" and x.dtype not in _KERNEL_DTYPES:
        return layer_norm_rows_reference(x, weight, bias, eps)
    if _native.use_native(backend, OP, x.device):
        return torch.ops.priormotion.layer_norm_rows(x, weight, bias, float(eps))
    return layer_norm_rows_reference(x, weight, bias, eps)


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::layer_norm_rows")
    def _(x, weight, bias, eps):
        torch._check(x.dim() >= 1, lambda: "x must be (..., C)")
        return x.new_empty(x.shape)
