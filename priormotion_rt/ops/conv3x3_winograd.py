# SPDX-License-Identifier: Apache-2.0
"""conv3x3_winograd: conv3x3_fused's function computed on the CPU by Winograd F(4x4, 3x3).

x (B, C_in, H, W) float32/bfloat16/float16, weight (C_out, C_in, 3, 3) in x's dtype, bias (C_out,)
any float dtype or None, add (B, C_out, H, W) in x's dtype or None, weight_t (36, C_in, C_out)
float32 = ``conv3x3_winograd_weight(weight)`` or None (then the call transforms weight itself) ->

    act(conv2d(x, weight, padding=1) + bias + add)        act = ReLU (NaN kept) if relu else identity

(B, C_out, H, W) channels-last in x's dtype.

The CPU computes each 4 x 4 output tile from its 6 x 6 input tile as A^T [(G w G^T) (.) (B^T d B)] A
(csrc/common/winograd_f32.h: the matrices, at the points 0, 1, -1, 1/2, -2), summing the 36
elementwise products over C_in as 36 float32 GEMMs: 4x fewer multiplies than a direct convolution,
at a float32 error a few times a direct convolution's (the table in tests/test_conv3x3_winograd.py).
Half types are widened exactly to float32 and the result rounded once. ``weight_t`` is G w G^T of
every filter, computed in float64 and rounded once to float32; the op checks a few of its filters
against ``weight`` bit for bit. The op convolves directly (conv3x3_fused's composite: float32 sums,
the epilogue in float32, one rounding) where the CPU's vector kernels do not take the channel
counts (both multiples of 16 with AVX-512, of 8 with AVX2), where an inf or NaN reached a transform
(it would spread over a whole tile), and on CUDA. The CPU engines run their float32 3x3 stride-1
convolutions through it where ``engine_route`` says so (``$PRIORMOTION_CONV3X3_WINOGRAD``).
"""
from __future__ import annotations

import torch

from priormotion_rt import _native
from priormotion_rt.ops.conv3x3_fused import conv3x3_fused_reference

OP = "conv3x3_winograd"


def conv3x3_winograd_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                               add: torch.Tensor | None = None, relu: bool = False,
                               weight_t: torch.Tensor | None = None) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle): conv3x3_fused's, in float64,
    rounded once (``weight_t`` only saves the op work; the function is weight's)."""
    return conv3x3_fused_reference(x, weight, bias, add, relu)


def conv3x3_winograd_weight(weight: torch.Tensor) -> torch.Tensor:
    """(C_out, C_in, 3, 3) float -> (36, C_in, C_out) float32: G w G^T of each filter in float64,
    rounded once. RuntimeError for inf/NaN weights (their transform would spread them over whole
    tiles)."""
    return torch.ops.priormotion.conv3x3_winograd_weight(weight)


def conv3x3_winograd(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                     add: torch.Tensor | None = None, relu: bool = False,
                     weight_t: torch.Tensor | None = None, backend: str = "auto") -> torch.Tensor:
    """act(conv3x3(x, weight) + bias + add), channels-last (see the module doc)."""
    if _native.use_native(backend, OP, x.device):
        return torch.ops.priormotion.conv3x3_winograd(x, weight, bias, add, bool(relu), weight_t)
    return conv3x3_winograd_reference(x, weight, bias, add, relu, weight_t)


def engine_route(dtype: torch.dtype, cin: int, cout: int) -> bool:
    """Whether the CPU plans run a 3x3 stride-1 padding-1 convolution of this dtype and channels
    through the op (the C++ engines' rule, so that the Python plans make the same choice)."""
    return _native.available() and bool(_native._C.conv3x3_winograd_route(dtype, cin, cout))


if _native.available():
    @torch.library.register_fake("priormotion::conv3x3_winograd")
    def _(x, weight, bias=None, add=None, relu=False, weight_t=None):
        torch._check(x.dim() == 4 and weight.dim() == 4, lambda: "x and weight must be 4-D")
        return x.new_empty((x.shape[0], weight.shape[0], x.shape[2], x.shape[3])).contiguous(
            memory_format=torch.channels_last)

    @torch.library.register_fake("priormotion::conv3x3_winograd_weight")
    def _(weight):
        torch._check(weight.dim() == 4, lambda: "weight must be 4-D")
        return weight.new_empty((36, weight.shape[1], weight.shape[0]), dtype=torch.float32)
