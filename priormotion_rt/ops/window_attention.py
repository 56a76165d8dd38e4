# SPDX-License-Identifier: Apache-2.0
"""window_attention: native CPU kernels for RVpE's three attention cores (TSA, SSA, PCA).

Each op computes ``softmax(scale * q k^T + bias) v`` per head with ``scale = head_dim ** -0.5``,
softmax over the keys, float32 accumulation for every dtype (float32, bfloat16, float16; inputs and
output share the dtype). The semantics are those of the plain PyTorch cores in
:mod:`priormotion_rt.models.attention` (``temporal_self_attention``, ``window_attention_ssa``,
``cross_attention_pca``), which are the oracle of the tests and what ``backend="reference"`` runs.

Inference only: the native ops register no autograd formula. The wrappers raise if an input requires
grad with the native backend; use ``backend="reference"`` to train.

Layouts are read in place: only a strided channel (last) axis is copied; channel slices of wider
tensors, transposed batch/token axes and the like are read through their strides. float64 inputs
run the reference under ``backend="auto"`` (the kernels have no float64 path).

CPU engines (chosen per call): AVX-512 (fp32 math for every dtype, fast exp with relative error
<= 1.1e-6 on every weight >= 1e-6 of the row's largest), AMX for bfloat16 with an even head dim and
>= 32 keys (the products in bf16 with fp32 accumulation, P rounded to bf16 like the reference's
bf16 softmax output), AVX2 on CPUs without AVX-512 (the AVX-512 engine's arithmetic on 8 lanes),
and plain C++ elsewhere (``ATEN_CPU_CAPABILITY=default``, CPUs without AVX2/FMA/F16C).
``PRIORMOTION_NO_AMX=1`` keeps bfloat16 on the AVX-512 engine.

Defined behaviour beyond the reference: masked PCA keys are never read (NaN/Inf in an invalid
key's k or v cannot leak into the output; the reference multiplies them by 0), and a sample
without valid keys is exactly 0. Likewise the CPU kernels of SSA with shifted windows never pair a
token with the tokens of another region of its window: NaN/Inf in their k or v stay in their own
region, where the reference's softmax gives those pairs weight exactly 0 and then multiplies the
Inf/NaN v by it (NaN). On CUDA only the fp32 kernel skips those pairs; the tensor-core kernel
(fp16/bf16) multiplies their zero weights by v, as the reference does. Otherwise NaN/Inf propagate like the reference: a NaN in q poisons that query's row of its
head, a NaN in k or v every query that attends to it.
"""
from __future__ import annotations

import torch

from priormotion_rt import _native
from priormotion_rt.models.attention import (cross_attention_pca, temporal_self_attention,
                                             window_attention_ssa as _ssa_reference)

__all__ = ["window_attention_tsa", "window_attention_ssa", "window_attention_pca"]

_KERNEL_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _choose(backend: str, op: str, *tensors: torch.Tensor) -> bool:
    """True: run the native op. Refuses native calls that would give silently wrong gradients."""
    first = tensors[0]
    if backend == "auto" and first.dtype not in _KERNEL_DTYPES:
        return False  # float64 (or anything else the kernels lack): the reference, by design
    native = _native.use_native(backend, op, first.device)
    if native and torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        raise RuntimeError(
            f"{op}: the native kernel is inference-only (no backward); an input requires grad. "
            "Run under torch.no_grad()/torch.inference_mode(), or pass backend='reference' to "
            "train through the plain PyTorch core.")
    return native


def window_attention_tsa(qkv: torch.Tensor, heads: int, backend: str = "auto") -> torch.Tensor:
    """TSA core: full multi-head self-attention over the T tokens of each sequence.

    qkv:   (N, T, 3*C) float32/bfloat16/float16, last axis [q | k | v], C = heads * d
           (N = B*h*w cell sequences, T = 20 future steps; any N, T >= 0)
    heads: number of heads; C must be divisible by it
    returns (N, T, C), qkv's dtype. Inference only (see module doc).
    """
    if _choose(backend, "window_attention_tsa", qkv):
        return torch.ops.priormotion.window_attention_tsa(qkv, heads)
    return temporal_self_attention(qkv, heads)


def window_attention_ssa(qkv: torch.Tensor, heads: int, window: int, shift: int,
                         rel_bias_table: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """SSA core: Swin window self-attention with relative position bias and optional cyclic shift.

    qkv:            (B, H, W, 3*C) channels-last, last axis [q | k | v], C = heads * d;
                    H and W multiples of window
    heads:          number of heads
    window:         side w of the square windows (w*w tokens each)
    shift:          0 <= shift < window; the grid is rolled by (-shift, -shift) before windowing,
                    tokens attend only within their region of the shifted grid, and the result is
                    rolled back (done by index arithmetic in the kernel: no rolled copy, no mask)
    rel_bias_table: ((2w-1)^2, heads) float32 or qkv's dtype; pair (a, b) of a window reads row
                    (ya - yb + w - 1) * (2w - 1) + (xa - xb + w - 1)
    returns (B, H, W, C), qkv's dtype. Inference only (see module doc).
    """
    if _choose(backend, "window_attention_ssa", qkv, rel_bias_table):
        return torch.ops.priormotion.window_attention_ssa(qkv, heads, window, shift,
                                                          rel_bias_table)
    return _ssa_reference(qkv, heads, window, shift, rel_bias_table)


def window_attention_pca(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int,
                         key_valid: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """PCA core: every query attends to the valid keys of its sample.

    q:         (B, Nq, C) float32/bfloat16/float16, C = heads * d (Nq = h*w grid cells)
    k, v:      (B, Nk, C), q's dtype (Nk = instances, Nk >= 0)
    heads:     number of heads
    key_valid: (B, Nk) bool, True = a real key (the key padding mask, inverted)
    returns (B, Nq, C), q's dtype; all-zero rows for a sample with no valid key (also Nk = 0).
    Inference only (see module doc).
    """
    if _choose(backend, "window_attention_pca", q, k, v):
        return torch.ops.priormotion.window_attention_pca(q, k, v, heads, key_valid)
    return cross_attention_pca(q, k, v, heads, key_valid)


if _native.available():
    @torch.library.register_fake("priormotion::window_attention_tsa")
    def _(qkv, heads):
        torch._check(qkv.dim() == 3, lambda: "qkv must be (N, T, 3*C)")
        n, t, c3 = qkv.shape
        return qkv.new_empty((n, t, c3 // 3))

    @torch.library.register_fake("priormotion::window_attention_ssa")
    def _(qkv, heads, window, shift, rel_bias_table):
        torch._check(qkv.dim() == 4, lambda: "qkv must be (B, H, W, 3*C)")
        b, h, w, c3 = qkv.shape
        return qkv.new_empty((b, h, w, c3 // 3))

    @torch.library.register_fake("priormotion::window_attention_pca")
    def _(q, k, v, heads, key_valid):
        torch._check(q.dim() == 3, lambda: "q must be (B, Nq, C)")
        return q.new_empty(q.shape)
