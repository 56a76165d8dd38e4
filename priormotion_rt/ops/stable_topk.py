# SPDX-License-Identifier: Apache-2.0
"""stable_topk: the k largest values of each row in descending order, ties by the lower index first.

x (B, N) float32 (N >= 1, B >= 0), 0 <= k <= N -> (values (B, k) float32, indices (B, k) int64),
both contiguous, on x's device: exactly the first k entries of a stable ascending sort of -x,

    indices = torch.sort(-x, dim=1, stable=True).indices[:, :k]
    values  = x.gather(1, indices)

NaN ranks below every number, -inf included (NaNs last, in index order among themselves); +0.0 and
-0.0 compare equal (a tie: the lower index first; values keep x's bits, the sign of a zero too).
B = 0 or k = 0 give empty (B, k) outputs. (stable_topk_reference, below, is that sort in float64 on
the CPU, where torch.sort already puts NaN last and treats -0.0 == +0.0: the oracle and the
definition.)

PriorMotion's instance selection takes the 64 best peak scores of the 4,096 pattern cells (64 x 64)
per sample (non-peak cells keyed -1, models/rvpe.py select_instances). ATen's stable CUDA sort of
all 4,096 keys (a radix sort) took 41.7 us on the critical path of an H100 frame, for 64 of them.
The CUDA kernel gives each row one block of 1024 threads: the row as 64-bit composite keys (the
value's order-preserving key bits, then the inverted index) in shared memory, a bitonic sort (which
needs no stability: the composite keys are distinct), the first k written. Rows longer than 16,384
take the composite (ATen's sort, after canonicalising zeros). The CPU runs ATen's stable sort (the
reference's bits).
"""
from __future__ import annotations

import torch

from priormotion_rt import _native

OP = "stable_topk"


def stable_topk_reference(x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The plain PyTorch definition of the op (the test oracle): (values, indices) on x's device."""
    idx = torch.sort(-x.double().cpu(), dim=1, stable=True).indices[:, :k]
    idx = idx.to(x.device).contiguous()
    return x.gather(1, idx), idx


def stable_topk(x: torch.Tensor, k: int,
                backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The k largest values of each row of x (B, N), descending, ties by the lower index first
    -> (values (B, k), indices (B, k) int64) (see module doc)."""
    if backend == "auto" and x.dtype != torch.float32:  # no kernel dtype: the reference
        return stable_topk_reference(x, k)
    if _native.use_native(backend, OP, x.device):
        return torch.ops.priormotion.stable_topk(x, int(k))
    return stable_topk_reference(x, k)


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::stable_topk")
    def _(x, k):
        torch._check(x.dim() == 2, lambda: "x must be (B, N) float32")
        torch._check(0 <= k <= x.shape[1], lambda: "k must be in [0, N]")
        b = x.shape[0]
        return x.new_empty(b, k), x.new_empty(b, k, dtype=torch.int64)
