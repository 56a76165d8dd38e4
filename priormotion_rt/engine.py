# SPDX-License-Identifier: Apache-2.0
"""The C++ engine (csrc/engine/) seen from Python: its MotionNet on the CPU or a CUDA device.

``CppMotionNetPlan(model_or_state_dict, dtype, device)`` is a drop-in for
:class:`priormotion_rt.frozen.FrozenMotionNet` (``__call__(bev) -> (features, increments, class
logits, state logits)``) that runs the same frozen plan in C++ (on the CPU bit-identical outputs:
the same ops in the same order), with the GIL released and the engine's own thread-safety (one
engine shared by threads is serialised). ``frame(bev)`` runs the whole MotionNet frame to the
masked outputs; on CUDA it is one CUDA-graph replay on the current stream. C++ hosts use the same
class, ``priormotion::engine::MotionNetEngine``.
"""
from __future__ import annotations

from typing import Mapping

import torch

from priormotion_rt import _native

_PRECISION = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}
STAGE1_PREFIXES = ("stpn", "cell_classify", "motion_pred", "state_classify")


class _PointFrames:
    """Raw-point entries both plans share (csrc/engine/point_staging.h): samples are B lists of 5
    float32 (N, >=3) tensors on the CPU or the engine's device, transforms None or (B, 5, 4, 4)."""

    def voxelize(self, samples, transforms=None) -> torch.Tensor:
        """-> the (B, 5, 256, 256, 13) uint8 grid on the engine's device (queued, not waited for)."""
        return self._engine.voxelize(samples, transforms)

    def run_points(self, samples, transforms=None, copy_outputs: bool = True):
        """voxelize + frame in one call: -> (displacement, keep_mask, increments, class logits,
        state logits), float32; on CUDA one pinned copy, the voxel scatter and one graph replay."""
        return self._engine.run_points(samples, transforms, copy_outputs)


def available(device: str | torch.device = "cpu") -> bool:
    """Whether the loaded extension has the C++ MotionNet engine for `device`."""
    if not (_native.available() and hasattr(_native._C, "MotionNetEngine")):
        return False
    return torch.device(device).type == "cpu" or bool(_native._C.build_info()["with_cuda"])


class CppMotionNetPlan(_PointFrames):
    """The C++ engine's MotionNet plan, built from a MotionNet/PriorMotion module or a state dict
    (stage-1 keys: stpn.*, cell_classify.*, motion_pred.*, state_classify.*).

    tf32: CUDA float32 convolutions on TF32 tensor cores; cuda_graph: frame() captures one CUDA
    graph per input shape (__call__ never captures: it may itself run inside a caller's capture).
    """

    def __init__(self, model: torch.nn.Module | Mapping[str, torch.Tensor], dtype: torch.dtype,
                 device: str | torch.device = "cpu", tf32: bool = False, cuda_graph: bool = True,
                 threshold: float = 0.2):
        self.device = torch.device(device)
        if not available(self.device):
            raise RuntimeError(f"the loaded priormotion_rt._C has no C++ engine for {self.device} "
                               "(rebuild the extension; PRIORMOTION_CUDA=1 for CUDA)")
        if dtype not in _PRECISION:
            raise ValueError(f"dtype must be one of {list(_PRECISION)}, got {dtype}")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        sd = model.state_dict() if isinstance(model, torch.nn.Module) else model
        # float32 (or better) weights as given; the engine folds BN in float64 and casts once.
        sd = {k: v.detach().cpu() for k, v in sd.items() if k.split(".", 1)[0] in STAGE1_PREFIXES}
        self.dtype = dtype
        precision = "tf32" if tf32 else _PRECISION[dtype]
        self._engine = _native._C.MotionNetEngine(sd, precision, str(self.device), None,
                                                  cuda_graph, float(threshold))

    def __call__(self, bev: torch.Tensor):
        return self._engine.run_with_features(bev)

    def frame(self, bev: torch.Tensor, copy_outputs: bool = True):
        """bev -> (displacement, keep_mask, increments, class logits, state logits), float32."""
        return self._engine.run_frame(bev, copy_outputs)

    def report(self) -> list[str]:
        """What runs where (library routine or our kernel, per layer group; captured graphs)."""
        return list(self._engine.report())


def priormotion_available(device: str | torch.device = "cpu") -> bool:
    """Whether the loaded extension has the C++ PriorMotion engine for `device`."""
    return available(device) and hasattr(_native._C, "PriorMotionEngine")


class CppPriorMotionPlan(_PointFrames):
    """The C++ engine's PriorMotion (csrc/engine/priormotion_engine.h), deterministic inference
    (samples = 0, use_prior = True: Z0 is the prior mean), built from a PriorMotion module.

    frame(bev) -> (displacement, keep_mask, increments, class logits, state logits), float32; on
    CUDA one CUDA-graph replay per frame (captured on the first frame of each shape).
    """

    def __init__(self, model: torch.nn.Module, dtype: torch.dtype, device: str | torch.device = "cpu",
                 tf32: bool = False, cuda_graph: bool = True, threshold: float = 0.2):
        self.device = torch.device(device)
        if not priormotion_available(self.device):
            raise RuntimeError(f"the loaded priormotion_rt._C has no C++ PriorMotion engine for "
                               f"{self.device} (rebuild the extension; PRIORMOTION_CUDA=1 for CUDA)")
        if dtype not in _PRECISION:
            raise ValueError(f"dtype must be one of {list(_PRECISION)}, got {dtype}")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        sd = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        self.dtype = dtype
        precision = "tf32" if tf32 else _PRECISION[dtype]
        self._engine = _native._C.PriorMotionEngine(model.config.to_dict(), sd, precision,
                                                    str(self.device), cuda_graph, float(threshold))

    def frame(self, bev: torch.Tensor, copy_outputs: bool = True):
        return self._engine.run_frame(bev, copy_outputs)

    def report(self) -> list[str]:
        return list(self._engine.report())
