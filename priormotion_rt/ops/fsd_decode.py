# SPDX-License-Identifier: Apache-2.0
"""fsd_decode: one FSD step's output at low-resolution cost.

FSD decodes each step as ``conv2(relu(conv3x3(up_s(h)) + base))`` with ``up_s`` nearest x s. Along
each axis, output row ``s*i + p`` of a 3x3 convolution of ``up_s(h)`` only sees low-resolution rows
i-1, i (p = 0), i (0 < p < s-1) or i, i+1 (p = s-1), with the 3 taps summed into 2. So every output
sub-pixel phase is a 2x2 convolution of the low-resolution map: one 2x2 convolution with padding 1
and s*s*C output channels ("corners", ``fsd_corner_weight``) computes all phases at (h+1) x (w+1)
anchors, at 4 x s*s / 9 of the MACs per low-resolution pixel instead of 9 x s*s (x4: 1.8x fewer
than the full-resolution conv). The op then picks each pixel's phase, adds ``base`` (the
step-invariant half of the convolution), applies ReLU and the 1x1 convolution, in one pass.

corners (B, s*s*C, h+1, w+1)   phase blocks ordered (qy, qx, c); anchor a = (Y+1) // s, q = (Y+1) % s
        or (B, T, s*s*C, h+1, w+1): T steps over the same base in one call (on CUDA one launch
        instead of T, each thread's pixel of base read once for its group of steps)
base    (B, C, h*s, w*s)       same dtype (float32/bfloat16/float16)
weight  (K, C), bias (K,)      float32 or the input dtype
-> (B, K, h*s, w*s), or (B, T, K, h*s, w*s) for T steps, contiguous, input dtype; fp32 math. ReLU
   keeps NaN (torch.relu). scale >= 2. Step t of a (B, T, ...) call has the bits of a one-step call
   on corners[:, t]. The maps may come in any order of their two leading dims (e.g. a (T, B, ...)
   buffer transposed): each (b, t) map that is channels-last dense is read in place.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

OP = "fsd_decode"
_KERNEL_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _phase_taps(scale: int, dtype: torch.dtype, device) -> torch.Tensor:
    """(s, 2, 3) 0/1: for phase q, which of the 3x3 taps fall on corner tap 0 (row a-1) or 1 (row a)."""
    a = torch.zeros(scale, 2, 3, dtype=dtype, device=device)
    a[0, 0, 0] = a[0, 0, 1] = a[0, 1, 2] = 1           # q = 0: output row s*a - 1 (phase s-1 of a-1)
    if scale > 1:
        a[1, 0, 0] = a[1, 1, 1] = a[1, 1, 2] = 1       # q = 1: output row s*a (phase 0 of a)
        a[2:, 1, :] = 1                                # inner phases: all three taps on row a
    return a


def fsd_corner_weight(weight: torch.Tensor, scale: int) -> torch.Tensor:
    """(C, Cin, 3, 3) weight of the conv applied after nearest x scale -> the (s*s*C, Cin, 2, 2)
    corner weight (padding 1), blocks ordered (qy, qx, c). Exact in the weight's dtype up to the
    sums of <= 9 taps (use float64 and round once)."""
    if scale < 2:
        raise ValueError(f"scale must be >= 2 (a 2x2 corner spans 2 low-resolution rows), got {scale}")
    if weight.dim() != 4 or weight.shape[2:] != (3, 3):
        raise ValueError(f"weight must be (C, Cin, 3, 3), got {list(weight.shape)}")
    a = _phase_taps(scale, weight.dtype, weight.device)
    w = torch.einsum("yud,xve,cide->yxciuv", a, a, weight)  # (s, s, C, Cin, 2, 2)
    return w.reshape(scale * scale * weight.shape[0], weight.shape[1], 2, 2)


def fsd_decode_reference(corners: torch.Tensor, base: torch.Tensor, weight: torch.Tensor,
                         bias: torch.Tensor, scale: int) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle)."""
    if corners.dim() == 5:  # T steps: each step is the one-step op over the same base
        steps = [fsd_decode_reference(corners[:, t], base, weight, bias, scale)
                 for t in range(corners.shape[1])]
        if not steps:
            return base.new_empty((base.shape[0], 0, weight.shape[0], *base.shape[2:]))
        return torch.stack(steps, 1)
    b, c, hh, ww = base.shape
    h1, w1 = corners.shape[2:]
    blocks = corners.reshape(b, scale, scale, c, h1, w1).permute(0, 3, 1, 2, 4, 5)
    full = F.pixel_shuffle(blocks.reshape(b, c * scale * scale, h1, w1), scale)
    v = torch.relu(full[:, :, 1:hh + 1, 1:ww + 1].float() + base.float())
    out = F.conv2d(v, weight.float()[:, :, None, None], bias.float())
    return out.to(base.dtype).contiguous()


def decode_dispatch(op: str, reference, maps: torch.Tensor, base: torch.Tensor,
                    weight: torch.Tensor, bias: torch.Tensor, scale: int, backend: str):
    """The routing of the FSD decode ops (fsd_decode, fsd_tapsum_decode): an integer base refused
    (the reference would return integers, the kernels refuse it), dtypes the kernels lack
    (float64) to the reference under "auto", else the native op where `backend` allows it."""
    if not base.is_floating_point():
        raise RuntimeError(f"base must be float32, bfloat16 or float16 (float64: the reference), "
                           f"got {base.dtype}")
    if (backend == "auto" and base.dtype not in _KERNEL_DTYPES) or \
            not _native.use_native(backend, op, base.device):
        return reference(maps, base, weight, bias, scale)
    return getattr(torch.ops.priormotion, op)(maps, base, weight, bias, int(scale))


def decode_fake(maps: torch.Tensor, base: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The FSD decode ops' output for maps (B, ...) or (B, T, ...): (B, [T,] K, H, W)."""
    torch._check(base.dim() == 4, lambda: "base must be (B, C, H, W)")
    steps = (maps.shape[1],) if maps.dim() == 5 else ()
    return base.new_empty((base.shape[0], *steps, weight.shape[0], base.shape[2], base.shape[3]))


def fsd_decode(corners: torch.Tensor, base: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
               scale: int, backend: str = "auto") -> torch.Tensor:
    """Phase pick + base + ReLU + 1x1 conv of one FSD step (see module doc)."""
    return decode_dispatch(OP, fsd_decode_reference, corners, base, weight, bias, scale, backend)


if _native.available():
    @torch.library.register_fake("priormotion::fsd_decode")
    def _(corners, base, weight, bias, scale):
        return decode_fake(corners, base, weight)
