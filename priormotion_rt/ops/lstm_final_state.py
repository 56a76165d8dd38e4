# SPDX-License-Identifier: Apache-2.0
"""lstm_final_state: one nn.LSTM layer over T steps, returning only the last (h, c).

x (N, T, I), w_ih (4H, I), w_hh (4H, H), b_ih and b_hh (4H,), all float32 on one device
-> (h_T, c_T), each (N, H) float32, contiguous, from the zero state with PyTorch's gate order
   (i, f, g, o):  gates = x_t W_ih^T + b_ih + h W_hh^T + b_hh;  c = sig(f) c + sig(i) tanh(g);
   h = sig(o) tanh(c). T = 0 gives zeros. NaN/inf propagate as in that formula.

PriorMotion's instance encoder (`models/rvpe.py: InstanceEncoder`) runs it over each sample's 64
instances' 20-step trajectories (N = 64 B, T = 20, I = 15, H = 64) and keeps h_T (P_V). Step by step
through cuBLAS that is 40 small GEMMs and 20 gate kernels (~0.14 ms in the H200 profile,
bench/results/nvidia-h200.md); the CUDA kernel runs all steps in one launch (H in {16, 32, 64};
other sizes take the step-by-step composite). On the CPU: ATen's LSTM layer (oneDNN), 2.3x faster
here than a step loop of one addmm and the gate math a step.
"""
from __future__ import annotations

import torch

from priormotion_rt import _native

OP = "lstm_final_state"


def lstm_final_state_reference(x: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor,
                               b_ih: torch.Tensor, b_hh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The plain PyTorch definition of the op (the test oracle; any float dtype, computed in x's)."""
    n, t, _ = x.shape
    hid = w_hh.shape[1]
    h = x.new_zeros(n, hid)
    c = x.new_zeros(n, hid)
    for s in range(t):
        i, f, g, o = (x[:, s] @ w_ih.t() + b_ih + h @ w_hh.t() + b_hh).chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
    return h.contiguous(), c.contiguous()


def lstm_final_state(x: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor, b_ih: torch.Tensor,
                     b_hh: torch.Tensor, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The last (h, c) of one LSTM layer over x (see module doc)."""
    if backend == "auto" and x.dtype != torch.float32:
        return lstm_final_state_reference(x, w_ih, w_hh, b_ih, b_hh)
    if _native.use_native(backend, OP, x.device):
        return tuple(torch.ops.priormotion.lstm_final_state(x, w_ih, w_hh, b_ih, b_hh))
    return lstm_final_state_reference(x, w_ih, w_hh, b_ih, b_hh)


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::lstm_final_state")
    def _(x, w_ih, w_hh, b_ih, b_hh):
        torch._check(x.dim() == 3, lambda: "x must be (N, T, I)")
        torch._check(w_hh.dim() == 2, lambda: "w_hh must be (4H, H)")
        shape = (x.shape[0], w_hh.shape[1])
        return x.new_empty(shape), x.new_empty(shape)
