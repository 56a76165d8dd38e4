# SPDX-License-Identifier: Apache-2.0
"""attention_mlp: the tail of a pre-norm transformer block (output projection, residual, LayerNorm,
MLP, residual) in one op.

x (N, C), attn (N, C) (the attention core's output) float32/bfloat16/float16, same dtype and device;
proj_weight (C, C), proj_bias (C,), norm_weight, norm_bias (C,), fc1_weight (H, C), fc1_bias (H,),
fc2_weight (C, H), fc2_bias (C,), all in x's dtype and on x's device; eps >= 0
-> out (N, C), x's dtype, contiguous:

    p   = F.linear(attn, proj_weight, proj_bias)                    # in x's dtype (rounded)
    y   = x + p                                                     # in x's dtype
    n   = layer_norm_rows_reference(y, norm_weight, norm_bias, eps)  # float32, rounded once
    h   = F.gelu(F.linear(n, fc1_weight, fc1_bias))                 # exact (erf) GELU, in the dtype
    out = y + F.linear(h, fc2_weight, fc2_bias)

(attention_mlp_reference, below, is that composite in plain PyTorch: the oracle and the definition.)
N = 0 gives an empty (0, C). NaN/inf propagate as in the composite (a NaN in a row of x or attn
spreads over that row through the LayerNorm, and to no other row).

PriorMotion's TSA and Swin (SSA) blocks end this way after their attention core: TSA over N = 81,920
rows (64 x 64 positions x 20 steps) of C = 64 with H = 128; each Swin block over N = 4,096 rows of
C = 64 with H = 256, at batch 1. As separate ATen ops that tail is 3 GEMMs, the LayerNorm (with
its float32 casts), the GELU and 2 residual adds, each a pass over the (N, C) or (N, H) activations.
The CUDA kernel (fp16/bf16, C = 64, H a multiple of 64 up to 256, contiguous 16-byte-aligned rows;
other views are copied first) does the whole tail in one launch: a warp takes 16 rows at a time and
keeps them in registers from attn to out (proj, residual, LayerNorm, fc1, GELU, fc2, residual; the
weights staged once in shared memory), rounding to the dtype wherever the composite does, so only
the GEMMs' summation order differs. Everything else (the CPU, float32, other shapes) runs the
composite in C++ with the same ATen ops, so on the CPU the op equals the reference bit for bit.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops.layer_norm_rows import layer_norm_rows_reference

OP = "attention_mlp"
_KERNEL_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def attention_mlp_reference(x: torch.Tensor, attn: torch.Tensor, proj_weight: torch.Tensor,
                            proj_bias: torch.Tensor, norm_weight: torch.Tensor,
                            norm_bias: torch.Tensor, fc1_weight: torch.Tensor,
                            fc1_bias: torch.Tensor, fc2_weight: torch.Tensor,
                            fc2_bias: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle)."""
    y = x + F.linear(attn, proj_weight, proj_bias)
    n = layer_norm_rows_reference(y, norm_weight, norm_bias, eps)
    h = F.gelu(F.linear(n, fc1_weight, fc1_bias))
    return (y + F.linear(h, fc2_weight, fc2_bias)).contiguous()


def attention_mlp(x: torch.Tensor, attn: torch.Tensor, proj_weight: torch.Tensor,
                  proj_bias: torch.Tensor, norm_weight: torch.Tensor, norm_bias: torch.Tensor,
                  fc1_weight: torch.Tensor, fc1_bias: torch.Tensor, fc2_weight: torch.Tensor,
                  fc2_bias: torch.Tensor, eps: float = 1e-5, backend: str = "auto") -> torch.Tensor:
    """proj + residual + LayerNorm + MLP (GELU) + residual over the rows of x (see module doc)."""
    args = (x, attn, proj_weight, proj_bias, norm_weight, norm_bias, fc1_weight, fc1_bias,
            fc2_weight, fc2_bias)
    if backend == "auto" and x.dtype not in _KERNEL_DTYPES:
        return attention_mlp_reference(*args, eps)
    if _native.use_native(backend, OP, x.device):
        return torch.ops.priormotion.attention_mlp(*args, float(eps))
    return attention_mlp_reference(*args, eps)


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::attention_mlp")
    def _(x, attn, proj_weight, proj_bias, norm_weight, norm_bias, fc1_weight, fc1_bias,
          fc2_weight, fc2_bias, eps):
        torch._check(x.dim() == 2, lambda: "x must be (N, C)")
        return x.new_empty(x.shape)
