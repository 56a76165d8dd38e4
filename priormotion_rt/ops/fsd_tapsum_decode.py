# SPDX-License-Identifier: Apache-2.0
"""fsd_tapsum_decode: one FSD step's output from 9 tap-sum maps of the low-resolution state.

FSD decodes each step as ``conv2(relu(conv3x3(up_s(h)) + base))`` with ``up_s`` nearest x s. Along
one axis, output row ``s*i + q`` of the 3x3 convolution sees low-resolution rows i-1 (tap "before",
q = 0 only), i, and i+1 (tap "after", q = s-1 only). With W_all = the sum of the 3 taps, that row is

    q = 0:          W_all h[i] + (W_before h[i-1] - W_before h[i])
    0 < q < s-1:    W_all h[i]
    q = s-1:        W_all h[i] + (W_after h[i+1] - W_after h[i])

(an identity: the first line is W_before h[i-1] + (W_centre + W_after) h[i]). In 2-D the rule is
applied along both axes, so every output pixel is a signed sum of 1, 3 or 9 values of the 9 maps
``sums[(ty, tx)] = W_ty,tx h`` (ty, tx in all, before, after: the 3x3 taps summed over each axis'
set, ``fsd_tapsum_weight``), which are one 1x1 convolution of h with 9*C output channels. That is
9 C x Cin products per low-resolution pixel where the 2x2 corner form (``fsd_decode``) needs
s*s*4 = 64 (x4) and the full-resolution convolution 9*s*s = 144: 7.1x fewer than the corners.

sums    (B, 9*C, h, w)         blocks ordered (ty, tx, c), types (all, before, after)
        or (B, T, 9*C, h, w):  T steps over the same base in one call
        float32 or base's dtype; values outside the map are 0 (the convolution's zero padding)
base    (B, C, h*s, w*s)       float32/bfloat16/float16: the step-invariant half of the conv + bias
weight  (K, C), bias (K,)      float32 or base's dtype
-> (B, K, h*s, w*s), or (B, T, K, h*s, w*s), contiguous, base's dtype; fp32 math in the order
   written above (the inner difference along x first, then the same rule along y over those
   values), then + base, ReLU (keeps NaN), the 1x1. Step t of a (B, T, ...) call has the bits of a
   one-step call on sums[:, t]. Each (b, t) map that is channels-last dense is read in place.

Numerics: the differences cancel (W_before h[i] is in both W_all h[i] and the correction), so the
sums' own rounding counts up to 9 times. With float32 sums that is below fp16/bf16 input rounding;
with sums rounded to fp16/bf16 the conv's error was 1.2x (rms) and 1.2-1.4x (max) that of the
reference's fp16/bf16 convolution on random LiDAR-scale maps (tests/test_fsd_tapsum_decode.py
checks 2x against the float64 truth).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

from .fsd_decode import decode_dispatch, decode_fake

OP = "fsd_tapsum_decode"
TAP_TYPES = ("all", "before", "after")
_TAPS = {"all": [0, 1, 2], "before": [0], "after": [2]}  # kernel index of dy (or dx) = -1, 0, +1


def fsd_tapsum_weight(weight: torch.Tensor) -> torch.Tensor:
    """(C, Cin, 3, 3) weight of the conv applied after nearest upsampling -> the (9*C, Cin, 1, 1)
    weight of the tap-sum maps, blocks ordered (ty, tx, c). Exact in the weight's dtype up to the
    sums of <= 9 taps (use float64 and round once)."""
    if weight.dim() != 4 or weight.shape[2:] != (3, 3):
        raise ValueError(f"weight must be (C, Cin, 3, 3), got {list(weight.shape)}")
    blocks = [weight[:, :, _TAPS[ty]][:, :, :, _TAPS[tx]].sum((2, 3))
              for ty in TAP_TYPES for tx in TAP_TYPES]
    return torch.cat(blocks)[:, :, None, None]


def _shift(x: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """x[..., i + dy, j + dx] with zeros outside (x: (B, C, h, w))."""
    h, w = x.shape[-2:]
    p = F.pad(x, (1, 1, 1, 1))
    return p[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]


def _classes(scale: int) -> list[str]:
    """Each phase q's rule along one axis: 'before' (q = 0), 'after' (q = s-1) or 'all' (inner)."""
    return ["before" if q == 0 else "after" if q == scale - 1 else "all" for q in range(scale)]


def _rule(v, t: str):
    """One axis' rule for phase class t: v(type, offset) is the map of that tap type at offset -1,
    0 or +1 along the axis."""
    if t == "all":
        return v("all", 0)
    off = -1 if t == "before" else 1
    return v("all", 0) + (v(t, off) - v(t, 0))


def fsd_tapsum_decode_reference(sums: torch.Tensor, base: torch.Tensor, weight: torch.Tensor,
                                bias: torch.Tensor, scale: int) -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle)."""
    if sums.dim() == 5:  # T steps: each step is the one-step op over the same base
        steps = [fsd_tapsum_decode_reference(sums[:, t], base, weight, bias, scale)
                 for t in range(sums.shape[1])]
        if not steps:
            return base.new_empty((base.shape[0], 0, weight.shape[0], *base.shape[2:]))
        return torch.stack(steps, 1)
    b, c, hh, ww = base.shape
    acc = torch.float64 if sums.dtype == torch.float64 else torch.float32
    y = sums.to(acc).reshape(b, 3, 3, c, hh // scale, ww // scale)
    m = {(ty, tx): y[:, a, e] for a, ty in enumerate(TAP_TYPES) for e, tx in enumerate(TAP_TYPES)}
    classes = _classes(scale)
    full = torch.empty(b, c, hh, ww, dtype=acc, device=sums.device)
    for cy in set(classes):
        for cx in set(classes):
            # along x first: xv(ty, dy) = the x rule over the maps of y-type ty at row i + dy
            def xv(ty, dy):
                return _rule(lambda tx, dx: _shift(m[(ty, tx)], dy, dx), cx)
            e = _rule(lambda ty, dy: xv(ty, dy), cy)
            for qy in (q for q in range(scale) if classes[q] == cy):
                for qx in (q for q in range(scale) if classes[q] == cx):
                    full[:, :, qy::scale, qx::scale] = e
    v = torch.relu(full + base.to(acc))
    out = F.conv2d(v, weight.to(acc)[:, :, None, None], bias.to(acc))
    return out.to(base.dtype).contiguous()


def fsd_tapsum_decode(sums: torch.Tensor, base: torch.Tensor, weight: torch.Tensor,
                      bias: torch.Tensor, scale: int, backend: str = "auto") -> torch.Tensor:
    """Tap-sum combination + base + ReLU + 1x1 conv of FSD steps (see module doc)."""
    return decode_dispatch(OP, fsd_tapsum_decode_reference, sums, base, weight, bias, scale,
                           backend)


if _native.available():
    @torch.library.register_fake("priormotion::fsd_tapsum_decode")
    def _(sums, base, weight, bias, scale):
        return decode_fake(sums, base, weight)
