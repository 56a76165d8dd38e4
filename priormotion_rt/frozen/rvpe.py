# SPDX-License-Identifier: Apache-2.0
"""Frozen RVpE pieces: the TSA block and the local motion encoder.

FrozenLocalMotion: the two Conv3d + BN + ReLU of models/rvpe.LocalMotionEncoder as channels-last-3d
PackedConvs (oneDNN; ATen's eager Conv3d takes its im2col path on the CPU, ~13x slower), then the
1x1 fold_proj as a PackedConv.

The TSA block (RVpE's temporal self-attention over the 20 tokens of each cell):

Reference (models/attention.TemporalSelfAttentionBlock), x (N, T, C) with N*T = 81,920 tokens:
    x = x + proj(attn(qkv(LN1(x))));  x = x + fc2(GELU(fc1(LN2(x))))
Here the four Linear layers run as oneDNN linears with weights prepacked once per token count
(``mkldnn._linear_pointwise``): GELU fused into fc1, both residual adds fused into proj and fc2 as
binary post-ops, the attention core is ``window_attention_tsa``. Two passes over the (N*T, 4C)
hidden activations and two over (N*T, C) disappear; the LayerNorms stay ATen's.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt.ops.window_attention import window_attention_tsa

from .conv import PackedConv, fold_batchnorm, widens


class FrozenLocalMotion:
    """__call__(m0 (B, Tf, 2, H, W)) -> F_M_local (B, D, h, w), LocalMotionEncoder's function."""

    def __init__(self, enc: torch.nn.Module, dtype: torch.dtype, device: torch.device | str):
        self.dtype = dtype
        conv = lambda c, bn: PackedConv(*fold_batchnorm(c, bn), c.stride, c.padding,  # noqa: E731
                                        dtype=dtype, device=device)
        self.conv1 = conv(enc.conv3d_1, enc.bn3d_1)
        self.conv2 = conv(enc.conv3d_2, enc.bn3d_2)
        self.proj = conv(enc.fold_proj, None)

    def __call__(self, m0: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = self.conv2(self.conv1(m0.permute(0, 2, 1, 3, 4).to(self.dtype)))  # (B, c2, t, h, w)
            b, c, t, h, w = x.shape
            # fold time into channels in the reference's (c, t) order, then the 1x1 projection
            x = x.contiguous().view(b, c * t, h, w)
            return self.proj(x, relu=False)


class PackedLinear:
    """y = act(x @ W^T + b) [+ add], oneDNN with the weight prepacked per row count (cached)."""

    def __init__(self, linear: torch.nn.Linear, dtype: torch.dtype, device: torch.device):
        self.dtype = dtype
        self.weight = linear.weight.detach().to(device, dtype).contiguous()
        self.bias = None if linear.bias is None else linear.bias.detach().to(device, dtype)
        # widened (conv.widens): float32 packs and bias (the dtype's values), one rounding out
        self.wide = widens(torch.device(device), dtype)
        if self.wide and self.bias is not None:
            self.bias = self.bias.float()
        self._packs: dict[int, torch.Tensor] = {}

    def _pack(self, rows: int) -> torch.Tensor:
        w = self._packs.get(rows)
        if w is None:
            w = self._packs[rows] = torch.ops.mkldnn._reorder_linear_weight(
                self.weight.float() if self.wide else self.weight, rows)
        return w

    def __call__(self, x: torch.Tensor, act: str = "none", add: torch.Tensor | None = None
                 ) -> torch.Tensor:
        w = self._pack(x.shape[0])
        if self.wide:
            x, add = x.float(), None if add is None else add.float()
        if add is not None:
            y = torch.ops.mkldnn._linear_pointwise.binary(x, add, w, self.bias, "add")
        else:  # algorithm "none": the exact (erf) GELU of F.gelu's default
            y = torch.ops.mkldnn._linear_pointwise(x, w, self.bias, act, [], "none")
        return y.to(self.dtype) if self.wide else y


class FrozenTSA:
    """__call__(x (N, T, C)) -> (N, T, C), the block's function (see module doc)."""

    def __init__(self, block: torch.nn.Module, dtype: torch.dtype, device: torch.device | str):
        device = torch.device(device)
        self.heads, self.dtype = block.heads, dtype
        self.norm1 = [t.detach().to(device, dtype) for t in (block.norm1.weight, block.norm1.bias)]
        self.norm2 = [t.detach().to(device, dtype) for t in (block.norm2.weight, block.norm2.bias)]
        self.eps1, self.eps2 = block.norm1.eps, block.norm2.eps
        self.qkv = PackedLinear(block.qkv, dtype, device)
        self.proj = PackedLinear(block.proj, dtype, device)
        self.fc1 = PackedLinear(block.mlp.fc1, dtype, device)
        self.fc2 = PackedLinear(block.mlp.fc2, dtype, device)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            n, t, c = x.shape
            x2 = x.reshape(n * t, c).to(self.dtype)
            h = F.layer_norm(x2, (c,), *self.norm1, self.eps1)
            qkv = self.qkv(h).view(n, t, 3 * c)
            attn = window_attention_tsa(qkv, self.heads, backend="native").reshape(n * t, c)
            x2 = self.proj(attn, add=x2)
            h = self.fc1(F.layer_norm(x2, (c,), *self.norm2, self.eps2), act="gelu")
            return self.fc2(h, add=x2).view(n, t, c)
