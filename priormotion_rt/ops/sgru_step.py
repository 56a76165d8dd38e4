# SPDX-License-Identifier: Apache-2.0
"""sgru_step: one step of PriorMotion's spatial GRU (DSpG's SGRU, design page section 3), and the
rollout of `steps` of them, with the step-invariant Z0 halves of both convolutions applied once.

Shapes (B batch, hid hidden channels, latent Z0 channels, H x W grid; design: 1, 64, 32, 64 x 64):

    h            (B, hid, H, W)          hidden state
    gate_z       (B, 2*hid, H, W)        conv3x3(Z0, gates.weight[:, :latent]) + gates.bias
    cand_z       (B, hid, H, W)          conv3x3(Z0, candidate.weight[:, :latent]) + candidate.bias
    gate_weight  (2*hid, hid, 3, 3)      gates.weight[:, latent:]      (the h half, padding 1)
    cand_weight  (hid, hid, 3, 3)        candidate.weight[:, latent:]
    -> h_next    (B, hid, H, W)          h's dtype and memory format

    u, r   = sigmoid(gate_z + conv3x3(h, gate_weight)).chunk(2)      update, reset gates
    c      = act(cand_z + conv3x3(r * h, cand_weight))               act = tanh or relu
    h_next = (1 - u) * h + u * c

Native kernel (CPU): float32 with hid a multiple of 16 in [16, 128] on an AVX-512 or AVX2 CPU runs both
convolutions as Winograd F(4x4, 3x3) (4x fewer multiplies; the transforms, GEMMs, z terms and gate
math fused per block of tiles; error vs float64 ~7e-7 a step on model-like inputs, within the
tests' 2e-5; PRIORMOTION_SGRU_CONV=direct selects the path below, =winograd2 F(2x2, 3x3)).
Otherwise both convolutions run in oneDNN on channels-last activations with weights
reordered once per weight tensor and cached, the z terms added inside the convolution, and the gate
math in two fused fp32 passes (AVX-512 / AVX2 sigmoid/tanh within 3 ulp of float64 for float32/float16
data; ~1e-4 relative for bfloat16 data, far below its 2^-9 rounding). float32, bfloat16 (AMX
through oneDNN where the CPU has it) and float16. Inference only: inputs that require grad
(with grad mode on) are refused; backend="reference" is the differentiable plain PyTorch version.
Channels-last inputs are the fast path; other layouts are converted on entry. The packed weights
are cached per weight tensor and repacked when its version counter moves (in-place ops, optimizer
steps, load_state_dict); writes through `.data` are not seen, so pass fresh tensors after those.
NaN and inf propagate as in the reference (a NaN in h reaches its 3 x 3 neighbourhood through the
convolutions; one in gate_z or cand_z only its own cell and channel); sigmoid(+-inf) = 1, 0 and
tanh(+-inf) = +-1.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from priormotion_rt import _native

OP = "sgru_step"
ROLLOUT_OP = "sgru_rollout"
CANDIDATES = ("tanh", "relu")
NATIVE_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _activation(candidate: str):
    if candidate not in CANDIDATES:
        raise ValueError(f"candidate must be 'tanh' or 'relu', got {candidate!r}")
    return torch.tanh if candidate == "tanh" else F.relu


def _refuse_grad(op: str, *tensors) -> None:
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
        raise RuntimeError(
            f"{op} is inference-only (the native kernel has no autograd formula) and an input "
            "requires grad: call it under torch.no_grad()/torch.inference_mode(), or pass "
            "backend='reference' for the differentiable plain PyTorch implementation")


_DECIDED: dict[tuple[str, str, str], bool] = {}


def _native_ok(backend: str, op: str, ref: torch.Tensor) -> bool:
    if backend not in _native.BACKENDS:
        raise ValueError(f"backend must be one of {_native.BACKENDS}, got {backend!r}")
    if backend == "auto" and ref.dtype not in NATIVE_DTYPES:
        return False  # e.g. float64: the reference is the definition, use it
    if torch.compiler.is_compiling():
        return backend == "native" or (backend == "auto" and _native.has_kernel(op, ref.device))
    key = (backend, op, ref.device.type)
    if key not in _DECIDED:  # the registrations do not change: ask (and warn) once
        _DECIDED[key] = _native.use_native(backend, op, ref.device)
    return _DECIDED[key]


# ------------------------------------------------------------------------------------------------
# Plain PyTorch definitions (the test oracle)

def sgru_step_reference(h: torch.Tensor, gate_z: torch.Tensor, cand_z: torch.Tensor,
                        gate_weight: torch.Tensor, cand_weight: torch.Tensor,
                        candidate: str = "tanh") -> torch.Tensor:
    """One step of the split formulation of dspg.SGRU.forward, in the inputs' dtype (shapes: module
    doc). h (B, hid, H, W), gate_z (B, 2*hid, H, W), cand_z (B, hid, H, W), gate_weight
    (2*hid, hid, 3, 3), cand_weight (hid, hid, 3, 3) -> h_next (B, hid, H, W)."""
    act = _activation(candidate)
    u, r = torch.sigmoid(gate_z + F.conv2d(h, gate_weight, padding=1)).chunk(2, dim=1)
    c = act(cand_z + F.conv2d(r * h, cand_weight, padding=1))
    return (1 - u) * h + u * c


def sgru_z_terms(z: torch.Tensor, gate_weight: torch.Tensor, gate_bias: torch.Tensor | None,
                 cand_weight: torch.Tensor, cand_bias: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The step-invariant halves: z (B, latent, H, W) and the full conv weights (2*hid, latent+hid,
    3, 3), (hid, latent+hid, 3, 3) with biases (2*hid,), (hid,) or None -> gate_z (B, 2*hid, H, W),
    cand_z (B, hid, H, W)."""
    zl = z.shape[1]
    gate_z = F.conv2d(z, gate_weight[:, :zl], gate_bias, padding=1)
    cand_z = F.conv2d(z, cand_weight[:, :zl], cand_bias, padding=1)
    return gate_z, cand_z


def sgru_rollout_reference(z: torch.Tensor, h0: torch.Tensor, gate_weight: torch.Tensor,
                           gate_bias: torch.Tensor | None, cand_weight: torch.Tensor,
                           cand_bias: torch.Tensor | None, steps: int,
                           candidate: str = "tanh") -> torch.Tensor:
    """dspg.SGRU.forward as a function of its weights: z (B, latent, H, W), h0 (B, hid, H, W),
    gate_weight (2*hid, latent+hid, 3, 3), gate_bias (2*hid,) | None, cand_weight
    (hid, latent+hid, 3, 3), cand_bias (hid,) | None -> hidden states (B, steps, hid, H, W)."""
    zl = z.shape[1]
    gate_z, cand_z = sgru_z_terms(z, gate_weight, gate_bias, cand_weight, cand_bias)
    wg = gate_weight[:, zl:].contiguous()
    wc = cand_weight[:, zl:].contiguous()
    h, states = h0, []
    for _ in range(steps):
        h = sgru_step_reference(h, gate_z, cand_z, wg, wc, candidate)
        states.append(h)
    if not states:
        return h0.new_empty((h0.shape[0], 0) + tuple(h0.shape[1:]))
    return torch.stack(states, dim=1)


# ------------------------------------------------------------------------------------------------
# Public functions

def sgru_step(h: torch.Tensor, gate_z: torch.Tensor, cand_z: torch.Tensor,
              gate_weight: torch.Tensor, cand_weight: torch.Tensor, candidate: str = "tanh",
              backend: str = "auto") -> torch.Tensor:
    """One SGRU step (module doc): h (B, hid, H, W), gate_z (B, 2*hid, H, W), cand_z
    (B, hid, H, W), gate_weight (2*hid, hid, 3, 3), cand_weight (hid, hid, 3, 3), all one dtype and
    device; candidate "tanh" | "relu" -> h_next (B, hid, H, W), h's dtype and memory format.
    backend: "auto" (native where it runs, else the reference), "native", "reference"."""
    if _native_ok(backend, OP, h):
        _refuse_grad(OP, h, gate_z, cand_z, gate_weight, cand_weight)
        return torch.ops.priormotion.sgru_step(h, gate_z, cand_z, gate_weight, cand_weight,
                                               candidate)
    return sgru_step_reference(h, gate_z, cand_z, gate_weight, cand_weight, candidate)


def sgru_rollout(z: torch.Tensor, h0: torch.Tensor, gate_weight: torch.Tensor,
                 gate_bias: torch.Tensor | None, cand_weight: torch.Tensor,
                 cand_bias: torch.Tensor | None, steps: int, candidate: str = "tanh",
                 backend: str = "auto") -> torch.Tensor:
    """`steps` SGRU steps from h0 with the Z0 halves applied once (= dspg.SGRU.forward).

    z (B, latent, H, W), h0 (B, hid, H, W); gate_weight (2*hid, latent+hid, 3, 3) and gate_bias
    (2*hid,) | None = SGRU.gates; cand_weight (hid, latent+hid, 3, 3) and cand_bias (hid,) | None =
    SGRU.candidate (Z0 channels first, as the module concatenates [Z0, h]).
    -> hidden states (B, steps, hid, H, W). The native result is a permuted (steps, B, H, W, hid)
    buffer, so each [:, t] is a dense channels-last map (what the next convolution wants); call
    .contiguous() for the default layout.
    """
    if _native_ok(backend, ROLLOUT_OP, h0):
        _refuse_grad(ROLLOUT_OP, z, h0, gate_weight, gate_bias, cand_weight, cand_bias)
        return torch.ops.priormotion.sgru_rollout(z, h0, gate_weight, gate_bias, cand_weight,
                                                  cand_bias, int(steps), candidate)
    return sgru_rollout_reference(z, h0, gate_weight, gate_bias, cand_weight, cand_bias, steps,
                                  candidate)


def sgru_module_candidate(module) -> str:
    """The candidate activation of a dspg.SGRU: "tanh" or "relu"."""
    name = getattr(module, "candidate_name", None)
    if name in CANDIDATES:
        return name
    if module.act is torch.tanh:
        return "tanh"
    if module.act is F.relu or module.act is torch.relu:
        return "relu"
    raise ValueError(f"cannot tell the candidate activation of {type(module).__name__}: "
                     f"{module.act}")


def sgru_forward(module, z: torch.Tensor, h0: torch.Tensor, steps: int | None = None,
                 backend: str = "auto") -> torch.Tensor:
    """sgru_rollout with a dspg.SGRU's weights: z (B, latent, H, W), h0 (B, hid, H, W)
    -> (B, steps or module.steps, hid, H, W), the function module.forward(z, h0) computes."""
    return sgru_rollout(z, h0, module.gates.weight, module.gates.bias, module.candidate.weight,
                        module.candidate.bias, module.steps if steps is None else steps,
                        sgru_module_candidate(module), backend=backend)


if _native.available():
    @torch.library.register_fake("priormotion::sgru_step")
    def _(h, gate_z, cand_z, gate_weight, cand_weight, candidate="tanh"):
        torch._check(h.dim() == 4, lambda: f"h must be (B, hid, H, W), got {tuple(h.shape)}")
        return torch.empty_like(h)

    @torch.library.register_fake("priormotion::sgru_rollout")
    def _(z, h0, gate_weight, gate_bias, cand_weight, cand_bias, steps, candidate="tanh"):
        torch._check(h0.dim() == 4, lambda: f"h0 must be (B, hid, H, W), got {tuple(h0.shape)}")
        torch._check(steps >= 0, lambda: f"steps must be >= 0, got {steps}")
        b, hid, hh, ww = h0.shape
        return h0.new_empty((steps, b, hh, ww, hid)).permute(1, 0, 4, 2, 3)
