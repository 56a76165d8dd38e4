# SPDX-License-Identifier: Apache-2.0
"""The frozen FSD decoder (DSpG's full-resolution step decoder) at low-resolution cost.

Reference (models/dspg.FSD): delta_t = conv2(relu(conv1([up4(h_t), Bf]))), conv1 3x3 over
(hidden + 32) channels at full resolution. Here, per frame:
    base    = conv3x3(Bf, conv1.weight[:, hidden:]) + conv1.bias       once (B, 32, H, W)
and per step t (several steps per call), as the C++ engine (same route rule):
  tap sums (the CPU's default; $PRIORMOTION_FSD_TAPSUM=1 / =0 picks either on any device):
    sums    = conv1x1(h_t, fsd_tapsum_weight(conv1.weight[:, :hidden]))
              (B, 9*32, h, w): the 3x3 taps summed per axis type (all, before, after)
    delta_t = fsd_tapsum_decode(sums, base, conv2)  each phase's signed sum of 1-9 values +
              base + ReLU + 1x1 conv, one pass over the steps of the call
  corners (CUDA's default):
    corners = conv2x2(h_t, fsd_corner_weight(conv1.weight[:, :hidden], 4), padding 1)
              (B, 16*32, h+1, w+1): all 16 sub-pixel phases of the up4 + 3x3 conv at 1/4 res
    delta_t = fsd_decode(corners, base, conv2)  phase pick + base + ReLU + 1x1 conv
The corner convolution is 1.1 GFLOP per step at 64 x 64 and the tap sums' 1x1 0.15 GFLOP, against
2.4 for conv1's hidden half at full resolution.
"""
from __future__ import annotations

import os

import torch

from priormotion_rt.ops import fsd_corner_weight, fsd_decode, fsd_tapsum_decode, fsd_tapsum_weight

from .conv import PackedConv, fold_batchnorm


def fsd_tapsum_route(device: torch.device) -> bool:
    """The C++ engine's rule (engine/priormotion_dspg.cpp): tap sums on the CPU, corners on CUDA,
    unless $PRIORMOTION_FSD_TAPSUM is 1 or 0."""
    v = os.environ.get("PRIORMOTION_FSD_TAPSUM")
    return v == "1" or (torch.device(device).type != "cuda" and v != "0")


class FrozenFSD:
    """__call__(hidden_states (B, T, hidden, h, w), features (B, C, h*s, w*s)) -> (B, T, K, H, W)."""

    def __init__(self, fsd: torch.nn.Module, dtype: torch.dtype, device: torch.device | str,
                 scale: int = 4):
        self.dtype, self.device, self.scale = dtype, torch.device(device), scale
        hidden = fsd.hidden
        w = fsd.conv1.weight.detach().double().cpu()
        b = fsd.conv1.bias.detach().double().cpu()
        self.tapsum = fsd_tapsum_route(self.device)
        if self.tapsum:
            self.maps = PackedConv(fsd_tapsum_weight(w[:, :hidden]), None, 1, 0, dtype=dtype,
                                   device=self.device)
        else:
            self.maps = PackedConv(fsd_corner_weight(w[:, :hidden], scale), None, 1, 1, dtype=dtype,
                                   device=self.device)
        self.decode = fsd_tapsum_decode if self.tapsum else fsd_decode
        self.base = PackedConv(w[:, hidden:], b, 1, 1, dtype=dtype, device=self.device)
        self.w2 = fsd.conv2.weight.detach()[:, :, 0, 0].float().to(self.device)
        self.b2 = fsd.conv2.bias.detach().float().to(self.device)

    def __call__(self, hidden_states: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            b, steps = hidden_states.shape[:2]
            base = self.base(features.to(self.dtype), relu=False)
            out = torch.empty((b, steps, self.w2.shape[0], *features.shape[2:]), dtype=self.dtype,
                              device=features.device)
            # As the engine: on CUDA up to 20 maps per conv and per decode call (one launch); on
            # the CPU step by step (one map alive).
            per = max(1, 20 // max(b, 1)) if features.is_cuda else 1
            for t0 in range(0, steps, per):
                n = min(per, steps - t0)
                hid = hidden_states[:, t0:t0 + n].to(self.dtype)
                maps = self.maps(hid.flatten(0, 1), relu=False)
                out[:, t0:t0 + n] = self.decode(maps.unflatten(0, (b, n)), base, self.w2, self.b2,
                                                self.scale)
            return out


class FrozenPatternBranch:
    """models/dspg.PatternBranch: stem conv-BN-ReLU, residual blocks, optional 1x1 projection.

    Each ResidualBlock ``relu(x + bn2(conv2(relu(bn1(conv1(x))))))`` is two PackedConvs: conv1 with
    BN folded and ReLU fused, conv2 with BN folded and the residual add + ReLU fused as post-ops.
    """

    def __init__(self, branch: torch.nn.Module, dtype: torch.dtype, device: torch.device | str):
        conv = lambda c, bn: PackedConv(*fold_batchnorm(c, bn), c.stride, c.padding,  # noqa: E731
                                        dtype=dtype, device=device)
        self.dtype = dtype
        self.stem = conv(branch.stem[0], branch.stem[1])
        self.blocks = [(conv(b.conv1, b.bn1), conv(b.conv2, b.bn2)) for b in branch.blocks]
        self.proj = (conv(branch.proj, None) if isinstance(branch.proj, torch.nn.Conv2d) else None)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = self.stem(x.to(self.dtype))
            for c1, c2 in self.blocks:
                x = c2(c1(x), relu=True, add=x)
            return x if self.proj is None else self.proj(x, relu=False)
