# SPDX-License-Identifier: Apache-2.0
"""The Python runtime: checkpoint in, per-frame predictions out.

    rt = Runtime("model.pth", device="cpu", precision="fp32")
    pred = rt.predict(sweeps)          # 5 point arrays (N_t, >=3), oldest first
    pred = rt.predict_bev(bev)         # (B, 5, H, W, 13) bool/uint8/float

On the CPU the MotionNet stage (the whole of MotionNet; PriorMotion's stage 1) runs as a frozen plan
(:mod:`priormotion_rt.frozen`: BN folded, oneDNN-prepacked convolutions with fused ReLU,
channels-last, the decoder's upsample/max/concat as one native op); PriorMotion's attention cores
and SGRU rollout run as priormotion ops; the rest is the reference model. Voxel scatter and
post-processing are native ops. ``native_kernels=False`` runs the plain reference throughout.
"""
from __future__ import annotations

import contextlib
import copy
import os
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

from priormotion_rt import _native
from priormotion_rt import checkpoint as ckpt
from priormotion_rt import engine
from priormotion_rt.cuda_graph import GraphedFrame, PinnedStaging
from priormotion_rt.engine import CppMotionNetPlan, CppPriorMotionPlan
from priormotion_rt.frozen import (FrozenFSD, FrozenLocalMotion, FrozenMotionNet,
                                   FrozenPatternBranch, FrozenTSA, supports_packing)
from priormotion_rt.models.motionnet import NUM_FUTURE_STEPS, MotionNet
from priormotion_rt.ops import motion_postprocess, voxelize
from priormotion_rt.ops.voxel_scatter import check_sweeps

PRECISIONS = {"fp32": torch.float32, "tf32": torch.float32, "fp16": torch.float16,
              "bf16": torch.bfloat16}
BEV_DTYPES = (torch.bool, torch.uint8, torch.float32, torch.float16, torch.bfloat16, torch.float64)


@dataclass
class Prediction:
    """Outputs for B samples on a H x W grid (float32 unless said).

    displacement    (B, 20, 2, H, W) cumulative metres, zeroed where keep_mask is False
    increments      (B, 20, 2, H, W) the raw per-step motion (MotionNet's motion head output)
    category_logits (B, 5, H, W)     bg, vehicle, pedestrian, bicycle, other
    state_logits    (B, 2, H, W)     static, moving
    keep_mask       (B, H, W) bool   MotionNet's eval mask (moving, foreground, |d_20| > 0.2 m)
    hypotheses      (B, K, 20, 2, H, W) cumulative, PriorMotion with samples=K > 0, else None
    timings_ms      per-stage wall times of this call
    """
    displacement: torch.Tensor
    increments: torch.Tensor
    category_logits: torch.Tensor
    state_logits: torch.Tensor
    keep_mask: torch.Tensor
    hypotheses: torch.Tensor | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    def numpy(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in ("displacement", "increments", "category_logits",
                                             "state_logits", "keep_mask", "hypotheses")}
        return {k: v.detach().cpu().numpy() for k, v in out.items() if v is not None}


class _Span:
    """One timed stage of a _Timer (a module-level class: defining it per call cost ~5 us a frame)."""
    __slots__ = ("timer", "name", "t0")

    def __init__(self, timer: "_Timer", name: str):
        self.timer, self.name = timer, name

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        timer = self.timer
        if timer.device.type == "cuda" and timer.sync:
            torch.cuda.synchronize(timer.device)
        timer.timings[self.name] = (time.perf_counter() - self.t0) * 1e3


class _Timer:
    def __init__(self, device: torch.device, timings: dict[str, float], sync: bool = True):
        self.device, self.timings, self.sync = device, timings, sync

    def __call__(self, name: str) -> _Span:
        return _Span(self, name)


def build_model(loaded: ckpt.LoadedCheckpoint) -> torch.nn.Module:
    """A reference nn.Module with the checkpoint's weights (strictly checked)."""
    if loaded.kind == ckpt.KIND_MOTIONNET:
        model = MotionNet()
        ckpt.strict_load(model, loaded.state_dict, loaded.source)
        return model
    if loaded.kind == ckpt.KIND_PRIORMOTION:
        from priormotion_rt.models.priormotion import load_priormotion
        return load_priormotion(loaded)
    raise ckpt.CheckpointError(f"{loaded.source}: unknown model kind {loaded.kind!r}")


class Runtime:
    """Runs a MotionNet or PriorMotion checkpoint (detected from the file) on one device.

    checkpoint: a path, a LoadedCheckpoint, or an nn.Module (MotionNet / PriorMotion) to wrap;
    precision: fp32 | tf32 (CUDA matmul/conv in TF32) | fp16 | bf16 (weights and activations);
    threads: CPU threads for torch (None leaves torch's setting);
    native_kernels: the C++ engine's MotionNet stage, and PriorMotion's attention cores and SGRU
        rollout as priormotion ops (False: the plain PyTorch reference model throughout);
    cuda_graph: on CUDA, replay one captured graph per frame shape (see the module doc);
    profile: on CUDA, synchronise after each stage so that timings_ms are GPU times;
    host_malloc: on the CPU, "retain" (glibc keeps freed blocks: no page faults a frame; process-
        wide, see priormotion_rt._native.host_malloc) or "system"; None: $PRIORMOTION_HOST_MALLOC,
        else "retain". The state is in .host_malloc.
    reuse_outputs: on CUDA with cuda_graph, return the captured frame's own output buffers instead
        of copies (as torch.compile's CUDA-graph mode does): this saves a device copy of every
        output each frame (23 MB for a MotionNet frame at 256 x 256), but the tensors of a
        Prediction are then overwritten by this Runtime's next frame of the same shape (on any
        thread); consume them on the current stream, or clone them, before that. Frames that
        replay no graph (the CPU, cuda_graph=False, the Python path's frames with samples > 0)
        and PriorMotion's hypotheses are fresh tensors either way.
    """

    def __init__(self, checkpoint: str | os.PathLike | ckpt.LoadedCheckpoint | torch.nn.Module,
                 device: str | torch.device = "cpu", precision: str = "fp32",
                 threads: int | None = None, native_kernels: bool = True,
                 cuda_graph: bool = True, profile: bool = False, host_malloc: str | None = None,
                 reuse_outputs: bool = False):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"device={device!r} but torch sees no CUDA device")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        if self.device.type not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu or cuda, got {device!r}")
        if precision == "tf32" and self.device.type != "cuda":
            raise ValueError("precision='tf32' is a CUDA mode; use fp32 or bf16 on the CPU")
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            torch.set_num_threads(threads)
        self.precision, self.dtype = precision, PRECISIONS[precision]
        # CUDA frames allocate little on the host: the process's malloc is changed for CPU only.
        self.host_malloc = _native.host_malloc(host_malloc, apply=self.device.type == "cpu")
        if isinstance(checkpoint, torch.nn.Module):
            # A copy: casting to the precision/device must not change the caller's module.
            model, self.source = copy.deepcopy(checkpoint), f"<{type(checkpoint).__name__} module>"
        else:
            loaded = checkpoint if isinstance(checkpoint, ckpt.LoadedCheckpoint) else ckpt.load(checkpoint)
            model, self.source = build_model(loaded), loaded.source
        self.kind = ckpt.KIND_MOTIONNET if isinstance(model, MotionNet) else ckpt.KIND_PRIORMOTION
        self.grid_multiple = 16 if self.kind == ckpt.KIND_MOTIONNET else model.config.grid_multiple
        model.eval()
        # The frozen plans fold BN from the weights as given (float32 or better), before the cast.
        self.plan = fsd_plan = tsa_plan = local_plan = None
        branch_plans = [None, None]
        cuda = self.device.type == "cuda"
        self.cuda_graph, self.profile = cuda and cuda_graph, profile
        if not isinstance(reuse_outputs, bool):
            raise TypeError(f"reuse_outputs must be a bool, got {type(reuse_outputs).__name__}")
        self.reuse_outputs = reuse_outputs
        self._graphs: dict[tuple, GraphedFrame | None] = {}
        self.graph_log: list[str] = []
        self._staging: list[PinnedStaging] | None = [] if cuda else None
        if native_kernels and cuda and engine.available(self.device):
            self.plan = CppMotionNetPlan(model, self.dtype, self.device, tf32=precision == "tf32",
                                         cuda_graph=cuda_graph)
        elif native_kernels and supports_packing(self.device, self.dtype):
            # The C++ engine's MotionNet plan where the build has it (the same ops and order as
            # the Python FrozenMotionNet, bit-identical, without the Python overhead).
            self.plan = (CppMotionNetPlan(model, self.dtype) if engine.available()
                         else FrozenMotionNet(model, self.dtype, self.device))
            if self.kind == ckpt.KIND_PRIORMOTION:
                fsd_plan = FrozenFSD(model.dspg.fsd, self.dtype, self.device)
                tsa_plan = FrozenTSA(model.rvpe.tsa, self.dtype, self.device)
                local_plan = FrozenLocalMotion(model.rvpe.local_motion, self.dtype, self.device)
                branch_plans = [FrozenPatternBranch(b, self.dtype, self.device)
                                for b in (model.dspg.dynamic_branch, model.dspg.static_branch)]
        # PriorMotion's default frame (samples = 0, use_prior) as one C++ engine call (CPU and CUDA:
        # measured faster than the Python path, bench/results); other modes keep the Python path.
        self.pm_engine = None
        if (native_kernels and self.kind == ckpt.KIND_PRIORMOTION and engine.priormotion_available(self.device)
                and (cuda or supports_packing(self.device, self.dtype))):
            self.pm_engine = CppPriorMotionPlan(model, self.dtype, self.device,
                                                tf32=precision == "tf32", cuda_graph=cuda_graph)
        self.model = model.to(self.device, self.dtype)
        if self.kind == ckpt.KIND_PRIORMOTION:
            self.model.stage1_plan, self.model.dspg.fsd_plan = self.plan, fsd_plan
            self.model.rvpe.tsa.plan, self.model.rvpe.local_motion.plan = tsa_plan, local_plan
            self.model.dspg.dynamic_branch.plan, self.model.dspg.static_branch.plan = branch_plans
        if self.kind == ckpt.KIND_PRIORMOTION:
            self.model.use_native_kernels(native_kernels)
        if self.dtype != torch.float32:  # oneDNN/cuDNN low-precision convolutions prefer NHWC
            for p in self.model.parameters():
                if p.dim() == 4:
                    p.data = p.data.contiguous(memory_format=torch.channels_last)
        self.last_timings: dict[str, float] = {}

    # -- inputs -------------------------------------------------------------------------------
    def _check_bev(self, bev: torch.Tensor) -> torch.Tensor:
        if not isinstance(bev, torch.Tensor):
            import numpy as np
            if not isinstance(bev, np.ndarray):
                raise TypeError(f"bev must be a torch.Tensor or numpy array, got {type(bev).__name__}")
            bev = torch.from_numpy(bev)
        if bev.dim() != 5 or bev.shape[1] != 5 or bev.shape[4] != 13:
            raise ValueError(f"bev must be (B, 5, H, W, 13), got {list(bev.shape)}")
        if bev.dtype not in BEV_DTYPES:
            raise TypeError(f"bev must be bool, uint8 or float, got {bev.dtype}")
        h, w = bev.shape[2:4]
        if h % self.grid_multiple or w % self.grid_multiple or h == 0 or w == 0:
            raise ValueError(f"bev grid {h} x {w}: both sides must be positive multiples of "
                             f"{self.grid_multiple} for {self.kind}")
        if bev.is_floating_point() and not torch.isfinite(bev).all():
            raise ValueError("bev contains NaN or infinite values")
        return bev.to(self.device, non_blocking=True)

    # -- prediction ---------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_bev(self, bev: torch.Tensor, samples: int = 0, seed: int | None = None,
                    use_prior: bool = True) -> Prediction:
        """bev (B, 5, H, W, 13) -> Prediction. samples=K > 0 adds K seeded hypotheses (PriorMotion)."""
        return self._run(bev, samples, seed, use_prior, {})

    def _flags(self):
        """cuDNN/cuBLAS TF32 on exactly for precision='tf32' (torch's cuDNN default is on)."""
        if self.device.type != "cuda":
            return contextlib.nullcontext()
        tf32 = self.precision == "tf32"
        stack = contextlib.ExitStack()
        stack.enter_context(torch.backends.cudnn.flags(enabled=True, benchmark=True,
                                                       deterministic=False, allow_tf32=tf32))
        old = torch.backends.cuda.matmul.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = tf32
        stack.callback(setattr, torch.backends.cuda.matmul, "allow_tf32", old)
        return stack

    def _frame(self, bev: torch.Tensor, use_prior: bool) -> tuple[torch.Tensor, ...]:
        """grid -> (displacement, keep, increments, class logits, state logits), no samples."""
        if self.kind == ckpt.KIND_MOTIONNET:
            if isinstance(self.plan, CppMotionNetPlan) and self.device.type == "cuda":
                return self.plan.frame(bev, not self.reuse_outputs)  # one replay in the engine
            inc, cls, state = self.plan(bev)[1:] if self.plan is not None else self.model(bev)
            inc = inc.reshape(bev.shape[0], NUM_FUTURE_STEPS, 2, *bev.shape[2:4])
        else:
            out = self.model(bev, samples=0, use_prior=use_prior)
            inc, cls, state = out.increments, out.class_logits, out.state_logits
        inc, cls, state = inc.float(), cls.float(), state.float()
        disp, keep = motion_postprocess(inc, cls, state)
        return disp, keep, inc, cls, state

    def _graphed_frame(self, bev: torch.Tensor, use_prior: bool) -> tuple[torch.Tensor, ...] | None:
        """The frame as one graph replay, or None where it cannot be captured (logged once)."""
        if self.kind == ckpt.KIND_MOTIONNET and isinstance(self.plan, CppMotionNetPlan):
            return None  # the C++ engine captures and replays MotionNet frames itself
        key = (tuple(bev.shape), bev.dtype, use_prior)
        if key not in self._graphs:
            try:
                self._graphs[key] = GraphedFrame(lambda x: self._frame(x, use_prior), bev)
                self.graph_log.append(f"CUDA graph captured for bev {list(bev.shape)} {bev.dtype}")
            except Exception as e:  # noqa: BLE001 - any capture failure falls back to eager
                self._graphs[key] = None
                self.graph_log.append(f"CUDA graph capture failed for bev {list(bev.shape)} "
                                      f"{bev.dtype}, running eagerly: {type(e).__name__}: {e}")
        g = self._graphs[key]
        return None if g is None else g(bev, copy=not self.reuse_outputs)

    def _engine_only(self, samples: int, use_prior: bool) -> bool:
        """Whether a frame runs whole in a C++ engine, which sets its own cuDNN/cuBLAS flags (the
        precision's TF32 and cuDNN benchmark, passed per convolution or scoped around its matmuls),
        so that the Python flag context (~16 us a frame on CUDA) can be skipped."""
        return use_prior and self._points_engine(samples) is not None

    def _run(self, bev: torch.Tensor, samples: int, seed: int | None, use_prior: bool,
             timings: dict[str, float]) -> Prediction:
        if self._engine_only(samples, use_prior):
            return self._run_flagged(bev, samples, seed, use_prior, timings)
        with self._flags():
            return self._run_flagged(bev, samples, seed, use_prior, timings)

    def _run_flagged(self, bev: torch.Tensor, samples: int, seed: int | None, use_prior: bool,
                     timings: dict[str, float]) -> Prediction:
        timer = _Timer(self.device, timings, self.profile)
        if samples < 0:
            raise ValueError(f"samples must be >= 0, got {samples}")
        if self.kind == ckpt.KIND_MOTIONNET and (samples or not use_prior):
            raise ValueError("MotionNet has no latent: samples must be 0 and use_prior True")
        bev = self._check_bev(bev)
        b, _, h, w, _ = bev.shape
        hyp = None
        if use_prior and self.pm_engine is not None:
            if samples > 0:  # the hypotheses from the Python path; the Z0 = mu outputs below from the
                # engine, so that they do not depend on whether hypotheses were asked for
                with timer("hypotheses"):
                    hyp = self.model(bev, samples=samples, seed=seed).hypotheses.float()
            with timer("frame"):  # model + post-processing in one engine call (CUDA: one replay)
                disp, keep, inc, cls, state = self.pm_engine.frame(bev, not self.reuse_outputs)
            self.last_timings = timings
            return Prediction(disp, inc, cls, state, keep, hyp, dict(timings))
        if samples == 0 and self.device.type == "cuda":
            with timer("frame"):  # model + post-processing in one replay (or one engine call)
                out = self._graphed_frame(bev, use_prior) if self.cuda_graph else None
                if out is None:
                    out = self._frame(bev, use_prior)
            disp, keep, inc, cls, state = out
            self.last_timings = timings
            return Prediction(disp, inc, cls, state, keep, None, dict(timings))
        with timer("model"):
            if self.kind == ckpt.KIND_MOTIONNET and self.plan is not None:
                _, inc, cls, state = self.plan(bev)
            elif self.kind == ckpt.KIND_MOTIONNET:
                inc, cls, state = self.model(bev)
                inc = inc.reshape(b, NUM_FUTURE_STEPS, 2, h, w)
            else:
                out = self.model(bev, samples=samples, seed=seed, use_prior=use_prior)
                inc, cls, state, hyp = out.increments, out.class_logits, out.state_logits, out.hypotheses
            inc, cls, state = inc.float(), cls.float(), state.float()
        with timer("postprocess"):
            disp, keep = motion_postprocess(inc, cls, state)
        self.last_timings = timings
        return Prediction(disp, inc, cls, state, keep, None if hyp is None else hyp.float(),
                          dict(timings))

    def _points_engine(self, samples: int):
        """The C++ engine plan that runs CUDA frames from raw points whole, or None. On CUDA the
        Python way (per sweep: convert, pin, copy, launch) costs about as much as the MotionNet
        graph itself; the engine packs every sweep into one pinned copy and voxelizes on the
        device in the same call. The CPU (where the model dominates) and the Python-path modes
        voxelize first, then run predict_bev's path."""
        if self.device.type != "cuda" or samples:
            return None
        if self.kind == ckpt.KIND_MOTIONNET:
            return self.plan if isinstance(self.plan, CppMotionNetPlan) else None
        return self.pm_engine

    def _predict_points(self, eng, samples_sweeps: Sequence[Sequence[Any]], transforms: Any) -> Prediction:
        staged = [check_sweeps(list(sw), None if transforms is None else transforms[i])
                  for i, sw in enumerate(samples_sweeps)]
        pts = [[p if p.device.type == "cpu" else p.to(self.device) for p in sweeps]
               for sweeps, _ in staged]
        tf = None if transforms is None else torch.stack([t for _, t in staged])
        timings: dict[str, float] = {}
        timer = _Timer(self.device, timings, self.profile)
        # No Python flag context: the engine sets its own (see _engine_only).
        if self.profile:  # the two halves, each synchronised: stage times
            with timer("voxelize"):
                grid = eng.voxelize(pts, tf)
            with timer("frame"):  # as run_points: the 0/1 grid as bool takes occupancy_conv
                out = eng.frame(grid.view(torch.bool), not self.reuse_outputs)
        else:
            with timer("voxelize+frame"):  # one engine call
                out = eng.run_points(pts, tf, not self.reuse_outputs)
        disp, keep, inc, cls, state = out
        self.last_timings = timings
        return Prediction(disp, inc, cls, state, keep, None, dict(timings))

    def _stage(self, sweeps: list, sample: int) -> list:
        """On CUDA, host point arrays through pinned buffers (one set per batch slot)."""
        if self._staging is None:
            return sweeps
        while len(self._staging) <= sample:
            self._staging.append(PinnedStaging(self.device))
        return self._staging[sample].to_device(sweeps)

    def predict_many(self, samples_sweeps: Sequence[Sequence[Any]], transforms: Any = None,
                     samples: int = 0, seed: int | None = None) -> Prediction:
        """A batch of B samples from raw points: B sequences of 5 point arrays (each as for
        :meth:`predict`); transforms: None or B (5, 4, 4) poses. Returns a Prediction of batch B."""
        if isinstance(samples_sweeps, (str, bytes)) or not hasattr(samples_sweeps, "__len__"):
            raise TypeError("samples_sweeps must be a sequence of samples, each 5 point arrays")
        if len(samples_sweeps) == 0:
            raise ValueError("samples_sweeps must hold at least one sample, got an empty sequence")
        if transforms is not None and len(transforms) != len(samples_sweeps):
            raise ValueError(f"transforms must hold one (5, 4, 4) pose set per sample "
                             f"({len(samples_sweeps)}), got {len(transforms)}")
        for i, sweeps in enumerate(samples_sweeps):
            if isinstance(sweeps, (str, bytes)) or not hasattr(sweeps, "__len__") or len(sweeps) != 5:
                raise ValueError(f"samples_sweeps[{i}] must hold 5 point arrays (oldest first)")
        eng = self._points_engine(samples)
        timings: dict[str, float] = {}
        with torch.inference_mode():
            if eng is not None:
                return self._predict_points(eng, samples_sweeps, transforms)
            with _Timer(self.device, timings, self.profile)("voxelize"):
                grid = torch.stack([voxelize(self._stage(list(sw), i),
                                             None if transforms is None else transforms[i],
                                             device=self.device)
                                    for i, sw in enumerate(samples_sweeps)])
            # voxelize's uint8 grid is 0/1: as bool the engines' first layer is occupancy_conv
            # on every device, with no host sync to find that out
            return self._run(grid.view(torch.bool), samples, seed, True, timings)

    def predict(self, sweeps: Sequence[Any], transforms: Any = None, samples: int = 0,
                seed: int | None = None) -> Prediction:
        """One sample from raw points: 5 arrays (N_t, >=3) (numpy or torch), oldest first;
        transforms: optional (5, 4, 4) poses of each sweep into the current frame."""
        if isinstance(sweeps, (str, bytes)) or not hasattr(sweeps, "__len__"):
            raise TypeError("sweeps must be a sequence of 5 point arrays, oldest first")
        if len(sweeps) != 5:
            raise ValueError(f"sweeps must hold 5 point arrays (oldest first), got {len(sweeps)}")
        eng = self._points_engine(samples)
        timings: dict[str, float] = {}
        with torch.inference_mode():
            if eng is not None:
                return self._predict_points(eng, [sweeps], None if transforms is None else [transforms])
            with _Timer(self.device, timings, self.profile)("voxelize"):
                grid = voxelize(self._stage(list(sweeps), 0), transforms, device=self.device)
            return self._run(grid[None].view(torch.bool), samples, seed, True, timings)  # as above
