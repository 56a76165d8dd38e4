# SPDX-License-Identifier: Apache-2.0
"""One frozen convolution: folded BatchNorm, a prepacked oneDNN weight, fused ReLU / residual add.

On the CPU with oneDNN the weight is reordered once per input shape into oneDNN's blocked layout
(``mkldnn._reorder_convolution_weight``, what Inductor's freezing emits) and the convolution runs as
``mkldnn._convolution_pointwise`` with the ReLU as a post-op, so the activation never makes a second
pass. The input shape matters: oneDNN picks its kernel for the batch and spatial size it is packed
for, and a weight packed for batch 1 runs up to 4x slower on a batch of 5 frames, so packs are
cached per input shape. bf16 on a CPU whose oneDNN has only float32 runs the float32 primitive on
widened operands, rounded once (``widens``). Elsewhere (CUDA, no oneDNN) the same folded weights run
through ``F.conv2d``. 3x3 stride-1 padding-1 convolutions that ``conv3x3_winograd``'s route takes
(float32 with channel counts the CPU's vector kernels take; ``$PRIORMOTION_CONV3X3_WINOGRAD``) run
as that op instead: Winograd F(4x4, 3x3), 2-3.5x faster than oneDNN's direct kernels here.
"""
from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from priormotion_rt.ops.conv3x3_winograd import conv3x3_winograd_weight
from priormotion_rt.ops.conv3x3_winograd import engine_route as winograd_route

CL = torch.channels_last


def _native_packing(dtype: torch.dtype) -> bool:
    """Whether this CPU's oneDNN runs dtype natively (bf16: AVX512-BF16 or AMX; fp16: AVX512-FP16)."""
    if dtype == torch.float32:
        return True
    if dtype == torch.bfloat16:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    if dtype == torch.float16:
        return bool(torch.ops.mkldnn._is_mkldnn_fp16_supported())
    return False


def widens(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the plans run dtype's convolutions and linears as oneDNN float32 primitives on
    widened operands, rounding each result to dtype once (csrc/common/onednn.h, "Widening").

    That is the case for bf16 on a CPU whose oneDNN lacks it natively (AVX2-only x86: ATen's
    fallback there is a scalar low-precision im2col, ~20x slower than float32), and everywhere
    under PRIORMOTION_ONEDNN_WIDEN=1 (tests, measurements). oneDNN's native bf16 kernels do the
    same arithmetic (float32 sums, bias and post-ops, one rounding), so the function is the same up
    to the summation order."""
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    if dtype != torch.bfloat16:  # fp16 is no CPU precision of the runtime: ATen's path as before
        return False
    return not _native_packing(dtype) or os.environ.get("PRIORMOTION_ONEDNN_WIDEN") == "1"


def supports_packing(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether oneDNN prepacked convolutions serve this device and dtype (natively or widened)."""
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    return dtype == torch.bfloat16 or _native_packing(dtype)


@torch.no_grad()
def fold_batchnorm(conv: nn.Module, bn: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) in float64 of conv followed by eval-mode BN: y = s * (conv(x) - mean) + beta.

    Folded in float64 and rounded once to the run's dtype, so folding adds no rounding of its own."""
    w = conv.weight.detach().double()
    b = (conv.bias.detach().double() if conv.bias is not None
         else torch.zeros(w.shape[0], dtype=torch.float64, device=w.device))
    if bn is None:
        return w, b
    s = bn.weight.detach().double() / torch.sqrt(bn.running_var.detach().double() + bn.eps)
    w = w * s.view(-1, *([1] * (w.dim() - 1)))
    b = (b - bn.running_mean.detach().double()) * s + bn.bias.detach().double()
    return w, b


class PackedConv:
    """A 2-D (or 3-D) convolution with folded weights. ``__call__(x, relu=True, add=None)`` returns
    ``act(conv(x) + bias [+ add])`` channels-last in x's dtype; ``add`` (same shape as the output)
    is fused as oneDNN's binary post-op.

    weight (Cout, Cin, kh, kw) [or (Cout, Cin, kt, kh, kw): channels-last-3d, e.g. RVpE's Conv3d,
    which ATen otherwise runs through its slow im2col path, 13x slower here] and bias (Cout,) in any
    float dtype (float64 from fold_batchnorm); stride/padding ints or tuples.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, stride=1, padding=0, *,
                 dtype: torch.dtype, device: torch.device | str = "cpu"):
        self.device, self.dtype = torch.device(device), dtype
        dims = weight.dim() - 2
        if dims not in (2, 3):
            raise ValueError(f"PackedConv: weight must be 4-D or 5-D, got {list(weight.shape)}")
        tup = lambda v: [int(v)] * dims if isinstance(v, int) else [int(a) for a in v]  # noqa: E731
        self.stride, self.padding, self.dilation = tup(stride), tup(padding), [1] * dims
        self.format = CL if dims == 2 else torch.channels_last_3d
        self.weight = weight.detach().to(self.device, dtype).contiguous(memory_format=self.format)
        self.bias = None if bias is None else bias.detach().to(self.device, dtype)
        self.packed = supports_packing(self.device, dtype)
        # widened: the packs and the bias in float32 (the dtype's values, exact), one rounding out
        self.wide = self.packed and widens(self.device, dtype)
        self._wide_bias = None if self.bias is None or not self.wide else self.bias.float()
        self._packs: dict[tuple[int, ...], torch.Tensor] = {}
        # 3x3 stride-1 padding-1 convolutions that conv3x3_winograd's route takes (the C++ engines'
        # rule): Winograd F(4x4, 3x3) with the weight transformed once; none for inf/NaN weights.
        self.winograd = None
        if (self.device.type == "cpu" and dims == 2 and tuple(self.weight.shape[2:]) == (3, 3)
                and self.stride == [1, 1] and self.padding == [1, 1]
                and winograd_route(dtype, self.weight.shape[1], self.weight.shape[0])):
            try:
                self.winograd = conv3x3_winograd_weight(self.weight)
            except RuntimeError:
                self.winograd = None

    @property
    def out_channels(self) -> int:
        return self.weight.shape[0]

    def _pack(self, x: torch.Tensor) -> torch.Tensor:
        key = tuple(x.shape)
        w = self._packs.get(key)
        if w is None:
            w = torch.ops.mkldnn._reorder_convolution_weight(
                self.weight.float() if self.wide else self.weight, self.padding, self.stride,
                self.dilation, 1, list(key))
            self._packs[key] = w
        return w

    def __call__(self, x: torch.Tensor, relu: bool = True, add: torch.Tensor | None = None
                 ) -> torch.Tensor:
        if x.dtype != self.dtype:
            raise TypeError(f"PackedConv: input dtype {x.dtype} != the plan's {self.dtype}")
        if self.winograd is not None:
            return torch.ops.priormotion.conv3x3_winograd(x, self.weight, self.bias, add, relu,
                                                          self.winograd)
        if not self.packed:
            conv = F.conv2d if self.weight.dim() == 4 else F.conv3d
            y = conv(x, self.weight, self.bias, self.stride, self.padding)
            if add is not None:
                y = y + add
            return F.relu(y) if relu else y
        x = (x.float() if self.wide else x).contiguous(memory_format=self.format)
        w, bias = self._pack(x), self._wide_bias if self.wide else self.bias
        if add is None:
            y = torch.ops.mkldnn._convolution_pointwise(
                x, w, bias, self.padding, self.stride, self.dilation, 1,
                "relu" if relu else "none", [], "")
        else:
            add = (add.float() if self.wide else add).contiguous(memory_format=self.format)
            y = torch.ops.mkldnn._convolution_pointwise.binary(
                x, add, w, bias, self.padding, self.stride, self.dilation, 1, "add", None,
                "relu" if relu else None, [], "")
        return y.to(self.dtype) if self.wide else y
