# SPDX-License-Identifier: Apache-2.0
"""fsd_corner_decode: one FSD step from the low-resolution hidden map, the corners never stored.

fsd_decode (ops/fsd_decode.py) takes the corners of a step: the 2x2 convolution (padding 1) of the
hidden map h_t with ``fsd_corner_weight`` of the FSD conv's hidden half. The engine computed them
with cuDNN, 20 steps at once, (20, 512, 65, 65) fp16 = 86 MB written and read back. This op is the
same function with the convolution inside: on CUDA one tensor-core GEMM (M = anchors, N = s*s*C,
K = 4 * Cin) whose epilogue is fsd_decode's phase pick + base + ReLU + 1x1.

hidden        (B, Cin, h, w), or (B, T, Cin, h, w) for T steps over the same base (the two leading
              dims in any order of memory, e.g. the rollout's (T, B, h, w, Cin) buffer viewed
              (B, T, Cin, h, w): each channels-last dense map is read in place)
corner_weight (s*s*C, Cin, 2, 2)   fsd_corner_weight of the (C, Cin, 3, 3) hidden half
base          (B, C, h*s, w*s)     the step-invariant half of the conv (bias included)
weight (K, C), bias (K,)           the 1x1 output conv, float32 or the input dtype
-> (B, [T,] K, h*s, w*s) contiguous, input dtype.

The corners are float32 sums (at least: the CUDA fallback computes them in float64), never rounded
to the input dtype, which makes the op slightly more exact than conv2d + fsd_decode in fp16/bf16.
Tensor-core path (CUDA): fp16/bf16, Cin = 64, C = 32, s = 4, K = 2 (PriorMotion's FSD); every
other case runs the composite (conv2d in float32 + fsd_decode's float32 kernel, rounded once).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

OP = "fsd_corner_decode"


def fsd_corner_decode_reference(hidden: torch.Tensor, corner_weight: torch.Tensor,
                                base: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                                scale: int, compute_dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle): every step's corners by conv2d,
    each output pixel's phase block picked by pixel_shuffle, + base, ReLU, the 1x1; all in
    compute_dtype (float64 for the tolerance table's exact reference), rounded once at the end."""
    steps = hidden.dim() == 5
    b, c, hh, ww = base.shape
    maps = hidden.reshape(-1, *hidden.shape[-3:])                      # (B*T, Cin, h, w)
    corners = F.conv2d(maps.to(compute_dtype), corner_weight.to(compute_dtype), padding=1)
    h1, w1 = corners.shape[-2:]
    blocks = corners.reshape(-1, scale, scale, c, h1, w1).permute(0, 3, 1, 2, 4, 5)
    full = F.pixel_shuffle(blocks.reshape(-1, c * scale * scale, h1, w1), scale)
    full = full[:, :, 1:hh + 1, 1:ww + 1].reshape(b, -1, c, hh, ww)   # (B, T, C, H, W)
    v = torch.relu(full + base.to(compute_dtype)[:, None])
    out = torch.einsum("kc,btcyx->btkyx", weight.to(compute_dtype), v)
    out = out + bias.to(compute_dtype)[None, None, :, None, None]
    out = out.to(base.dtype).contiguous()
    return out if steps else out[:, 0].contiguous()


def fsd_corner_decode(hidden: torch.Tensor, corner_weight: torch.Tensor, base: torch.Tensor,
                      weight: torch.Tensor, bias: torch.Tensor, scale: int,
                      backend: str = "auto") -> torch.Tensor:
    """fsd_decode of conv2d(hidden, corner_weight, padding=1) without the corners (module doc)."""
    if backend == "auto" and base.dtype == torch.float64:  # no kernel; other dtypes: its error
        return fsd_corner_decode_reference(hidden, corner_weight, base, weight, bias, scale,
                                           torch.float64)
    if _native.use_native(backend, OP, base.device):
        return torch.ops.priormotion.fsd_corner_decode(hidden, corner_weight, base, weight, bias,
                                                       int(scale))
    return fsd_corner_decode_reference(hidden, corner_weight, base, weight, bias, scale)


if _native.available():
    @torch.library.register_fake("priormotion::fsd_corner_decode")
    def _(hidden, corner_weight, base, weight, bias, scale):
        torch._check(base.dim() == 4, lambda: "base must be (B, C, H, W)")
        steps = (hidden.shape[1],) if hidden.dim() == 5 else ()
        return base.new_empty((base.shape[0], *steps, weight.shape[0], base.shape[2], base.shape[3]))
