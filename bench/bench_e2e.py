# SPDX-License-Identifier: Apache-2.0
"""End-to-end frames (issue 6): raw points of one frame -> final outputs, on CPU or CUDA.

A frame = voxelize the 5 raw sweeps (host numpy arrays, copied to the device inside the frame) ->
model -> post-processing (cumulative displacement, keep mask; the logits come with them). The
outputs stay on the device; on CUDA the frame ends with one torch.cuda.synchronize.

impl (part of the JSON contract):
  ours_<prec>                 pm.Runtime(model, device, precision).predict / predict_many
                              (CUDA: fp32 tf32 fp16 bf16, one engine run_points call per frame:
                              pinned pack + copy of the points, device voxel scatter, graph
                              replay; CPU: fp32 bf16)
  torch_eager_<prec>          the reference model (priormotion_rt.models), eager, pm.voxelize on the
                              device, motion_postprocess_reference (plain PyTorch); fp16/bf16: the
                              model cast, 4-D/5-D weights channels-last (CUDA default: fp32, fp16;
                              CPU: fp32)
  torch_compile               torch.compile of the reference model + post-processing (voxelize
                              outside): CUDA mode="max-autotune" (Inductor's CUDA-graph mode);
                              CPU default mode with Inductor freezing (as bench_frames.py)
  torch_compile_nocudagraphs  CUDA only: mode="max-autotune-no-cudagraphs"
  The compiled precision is the row's "dtype" (--compile-dtypes; CUDA default fp16, CPU fp32,bf16).

Timing. CUDA: the implementations run one after another, each built alone (so its peak memory is
its own: torch.cuda.max_memory_allocated after reset_peak_memory_stats, taken after the build and
compilation, so it covers warm-up, CUDA-graph recording and the timed frames), >= 10 warm-up
frames, then per frame: synchronize (untimed), perf_counter, frame, synchronize, perf_counter.
Wall time, not CUDA events: the frame includes host work (argument checks, the host-to-device copy
of the points, kernel launches) that events would not see. CPU: the implementations of one
(model, batch) are timed in alternating rounds (benchmark.time_interleaved), as the machine is
shared. GC is off inside the timed frames. Compilation (first call) is timed separately
("compile_s"), bounded by --compile-timeout (a SIGALRM; on expiry the impl becomes an error row),
and excluded. TF32 is off for every implementation (fp32 means fp32) unless an implementation's
own setup turns it on (--eager-tf32: the fp32 baselines with PyTorch's default, cuDNN convolutions
in TF32); the row's "tf32" says what was in force while it was timed. cuDNN benchmark mode is on
(as in bench_kernels.py; --no-cudnn-benchmark), recorded as "cudnn_benchmark".

Correctness: each impl's outputs (CPU: its last timed frame; CUDA: its last warm-up frame, for ours
one run right after two frames of another input, decoy_samples) against
the fp32 eager reference on the same device: max |displacement difference| (the masked output, and
where both keep), max |difference| of the unmasked cumulative motion and of the logits, and the
number of cells whose keep mask disagrees. With the random-initialised weights (timings do not
depend on them; --checkpoint for real ones) the keep mask can be nearly empty, which makes the
masked figure vacuous: hence the unmasked one.

An implementation that raises becomes a row with "error" (median_ms None); the others still run.

    python bench/bench_e2e.py --device cpu --threads 2 --frames 20 --json e2e_cpu.json
    priormotion-rt bench --e2e --quick --batches 1          # the same through the CLI
    python bench/bench_e2e.py --report a.json b.json [--markdown FILE]  # tables from saved runs

The whole CUDA run does not fit one 10-minute call (max-autotune compiles of whole models take
minutes each): run it in parts, each writing its own JSON (rewritten after every (model, batch),
so a part killed by `timeout` keeps what it finished), then merge them with --report. Speed-ups
and goals pair ours with the baselines of the same part, which is why the compile parts time
ours_fp16 and torch_eager_fp32 again (seconds). bench/out/ is git-ignored and, like Inductor's
cache in /tmp, survives between calls on a warm machine.

    E="timeout 540 python bench/bench_e2e.py --device cuda"
    $E --models motionnet --no-compile --json bench/out/e2e_mn_eager.json
    $E --models priormotion --no-compile --json bench/out/e2e_pm_eager.json
    $E --models motionnet --batches 1 --impls ours_fp16,torch_eager_fp32,torch_compile \
       --compile-timeout 420 --json bench/out/e2e_mn_b1_compile.json
    $E --models priormotion --batches 1 --impls ours_fp16,torch_eager_fp32,torch_compile \
       --compile-timeout 420 --json bench/out/e2e_pm_b1_compile.json
    # then, as device time allows: torch_compile_nocudagraphs at batch 1, torch_compile at batch 8
    $E --batches 1 --impls ours_fp16,torch_compile_nocudagraphs --compile-timeout 240 \
       --json bench/out/e2e_b1_nocg.json
    python bench/bench_e2e.py --report bench/out/e2e_*.json --markdown auto
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import datetime
import gc
import json
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import priormotion_rt as pm  # noqa: E402
from priormotion_rt.benchmark import environment, summarize, time_fn, time_interleaved  # noqa: E402
from priormotion_rt.models import MotionNet  # noqa: E402
from priormotion_rt.models.motionnet import NUM_FUTURE_STEPS  # noqa: E402
from priormotion_rt.models.priormotion import build_priormotion  # noqa: E402
from priormotion_rt.ops.motion_postprocess import motion_postprocess_reference  # noqa: E402
from priormotion_rt.pointio import SAMPLE, load_sample  # noqa: E402

DTYPES = {"fp32": torch.float32, "tf32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}
OURS_PRECISIONS = {"cuda": ("fp32", "tf32", "fp16", "bf16"), "cpu": ("fp32", "bf16")}
EAGER_PRECISIONS = {"cuda": ("fp32", "fp16"), "cpu": ("fp32",)}
COMPILE_DTYPES = {"cuda": ("fp16",), "cpu": ("fp32", "bf16")}
COMPILE_MODES = {"torch_compile": "max-autotune", "torch_compile_nocudagraphs": "max-autotune-no-cudagraphs"}
MODELS = ("motionnet", "priormotion")
# Goals of issue 6 (CUDA, batch 1): frame latency of ours at the goal precision, and speed-ups.
GOAL_MS = {"motionnet": 1.0, "priormotion": 3.0}
GOAL_VS = {"torch_compile": 3.0, "torch_eager_fp32": 10.0}
RECORD_KEYS = ("name", "impl", "device", "dtype", "batch", "median_ms", "p90_ms", "p99_ms",
               "throughput", "peak_mem_mb", "frames")


class CompileTimeout(BaseException):
    """Raised by SIGALRM inside torch.compile's first call. A BaseException, so that the generic
    `except Exception` of Inductor's autotuning does not swallow it as one failed choice."""


@dataclass
class Impl:
    impl: str    # the contract name
    dtype: str   # precision of the row
    kind: str    # ours | eager | compile


def default_impls(device_type: str, compile_dtypes=None) -> list[Impl]:
    out = [Impl(f"ours_{p}", p, "ours") for p in OURS_PRECISIONS[device_type]]
    out += [Impl(f"torch_eager_{p}", p, "eager") for p in EAGER_PRECISIONS[device_type]]
    modes = list(COMPILE_MODES) if device_type == "cuda" else ["torch_compile"]
    for p in compile_dtypes or COMPILE_DTYPES[device_type]:
        out += [Impl(m, p, "compile") for m in modes]
    return out


def select_impls(impls: list[Impl], spec: str | None, device_type: str) -> list[Impl]:
    """--impls: comma list of names (ours_fp16, torch_eager_fp32, torch_compile, ...), the groups
    ours / eager / compile, or other precisions of the same families (e.g. torch_eager_bf16)."""
    if not spec:
        return impls
    out: list[Impl] = []
    for tok in (t.strip() for t in spec.split(",") if t.strip()):
        if tok in ("ours", "eager", "compile"):
            out += [i for i in impls if i.kind == tok]
        elif tok in COMPILE_MODES:
            if tok != "torch_compile" and device_type != "cuda":
                raise ValueError(f"{tok} is a CUDA implementation")
            out += [i for i in impls if i.impl == tok]
        elif tok.startswith(("ours_", "torch_eager_")):
            p = tok.rsplit("_", 1)[1]
            if p not in DTYPES or (tok.startswith("ours_") and p not in OURS_PRECISIONS[device_type]):
                raise ValueError(f"unknown or unsupported implementation {tok!r} on {device_type}")
            out.append(Impl(tok, p, "ours" if tok.startswith("ours_") else "eager"))
        else:
            raise ValueError(f"unknown implementation {tok!r}; names: "
                             + ", ".join(sorted({i.impl for i in impls})) + ", ours, eager, compile")
    seen, uniq = set(), []
    for i in out:
        if (i.impl, i.dtype) not in seen:
            seen.add((i.impl, i.dtype))
            uniq.append(i)
    return uniq


# -- inputs and models ---------------------------------------------------------------------------
def load_inputs(paths: list[str] | None) -> list[list[np.ndarray]]:
    """Samples of 5 sweeps: the bundled real nuScenes frame, or .npz files with points_0..4."""
    if not paths:
        return [load_sample()]
    out = []
    for p in paths:
        with np.load(p, allow_pickle=False) as d:
            out.append([np.ascontiguousarray(d[f"points_{i}"], dtype=np.float32) for i in range(5)])
    return out


class Models:
    """Fresh copies of the benchmarked models: random-initialised as bench_frames.py (MotionNet()
    after manual_seed(0), build_priormotion(seed=0)), or the modules of a checkpoint."""

    def __init__(self, checkpoint: str | None = None):
        self.loaded = None
        if checkpoint:
            from priormotion_rt import checkpoint as ckpt
            from priormotion_rt.runtime import build_model
            self.loaded = build_model(ckpt.load(checkpoint)).eval()
            self.kind = "motionnet" if isinstance(self.loaded, MotionNet) else "priormotion"

    def get(self, name: str) -> torch.nn.Module:
        if self.loaded is not None:
            if name != self.kind:
                raise ValueError(f"the checkpoint is a {self.kind} model, not {name}")
            return copy.deepcopy(self.loaded)
        if name == "motionnet":
            torch.manual_seed(0)
            return MotionNet().eval()
        return build_priormotion(seed=0).eval()


def reference_model(models: Models, name: str, prec: str, device: torch.device) -> torch.nn.Module:
    """The reference nn.Module on the device in `prec` (fp16/bf16: cast, weights channels-last,
    so cuDNN / oneDNN pick NHWC kernels and the activations follow)."""
    model = models.get(name).to(device, DTYPES[prec])
    if prec in ("fp16", "bf16"):
        for p in model.parameters():
            if p.dim() == 4:
                p.data = p.data.contiguous(memory_format=torch.channels_last)
            elif p.dim() == 5:
                p.data = p.data.contiguous(memory_format=torch.channels_last_3d)
    return model


def reference_fn(model: torch.nn.Module, name: str) -> Callable:
    """bev (B, 5, H, W, 13) -> (displacement, keep, increments, class, state): model + plain-PyTorch
    post-processing (motion_postprocess_reference, the op's oracle)."""
    def run(bev):
        if name == "motionnet":
            inc, cls, st = model(bev)
            inc = inc.reshape(bev.shape[0], NUM_FUTURE_STEPS, 2, *bev.shape[2:4])
        else:
            out = model(bev)
            inc, cls, st = out.increments, out.class_logits, out.state_logits
        inc, cls, st = inc.float(), cls.float(), st.float()
        disp, keep = motion_postprocess_reference(inc, cls, st)
        return disp, keep, inc, cls, st
    return run


def voxelize_batch(samples: list[list[np.ndarray]], device: torch.device) -> torch.Tensor:
    """The same voxelize as pm.Runtime.predict / predict_many: pm.voxelize per sample, stacked."""
    if len(samples) == 1:
        return pm.voxelize(list(samples[0]), device=device)[None]
    return torch.stack([pm.voxelize(list(s), device=device) for s in samples])


def batch_samples(inputs: list[list[np.ndarray]], batch: int) -> list[list[np.ndarray]]:
    return [inputs[i % len(inputs)] for i in range(batch)]


def decoy_samples(samples: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """The samples with every point moved 20 m along x: another frame of the same shapes. Ours run
    a few of these right before the frame whose outputs are checked, so outputs that a frame fails
    to write (fresh tensors left as allocated) hold the decoy's values, not a stale copy of an
    earlier frame of the same input, which the caching allocator would otherwise hand back."""
    out = []
    for sweeps in samples:
        moved = []
        for p in sweeps:
            q = np.array(p, dtype=np.float32, copy=True)
            q[:, 0] += 20.0
            moved.append(q)
        out.append(moved)
    return out


# -- building one implementation -------------------------------------------------------------------
def _set_tf32(on: bool, matmul: bool | None = None) -> None:
    """cuDNN convolutions (and matmuls, unless `matmul` says otherwise) in TF32 or not."""
    if torch.cuda.is_available():
        torch.backends.cuda.matmul.allow_tf32 = on if matmul is None else matmul
        torch.backends.cudnn.allow_tf32 = on


def _tf32_state() -> bool | None:
    if not torch.cuda.is_available():
        return None
    return bool(torch.backends.cuda.matmul.allow_tf32 or torch.backends.cudnn.allow_tf32)


@contextlib.contextmanager
def _deadline(seconds: float | None):
    """SIGALRM after `seconds` (main thread, POSIX); no-op without a budget."""
    if (not seconds or seconds <= 0 or not hasattr(signal, "setitimer")
            or threading.current_thread() is not threading.main_thread()):
        yield
        return

    def fire(signum, frame):
        raise CompileTimeout(f"compilation exceeded --compile-timeout {seconds:g} s")
    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def build(spec: Impl, name: str, models: Models, samples, device: torch.device,
          compile_timeout: float | None, reuse_outputs: bool = False) -> tuple[Callable[[], object], dict]:
    """(frame callable, extra row fields). The callable runs one whole frame from raw points and
    returns a Prediction (ours) or the reference tuple (baselines). reuse_outputs: ours return
    their captured graphs' output buffers (pm.Runtime(reuse_outputs=True)), as the torch_compile
    rows' CUDA-graph mode does, instead of fresh tensors (written by the graph's last kernel
    or cloned from its buffers: the engine's report says which)."""
    extra: dict = {}
    if spec.kind == "ours":
        rt = pm.Runtime(models.get(name), device=device, precision=spec.dtype,
                        reuse_outputs=reuse_outputs)
        if device.type == "cuda" and hasattr(rt, "cuda_graph"):
            extra["cuda_graph"] = bool(rt.cuda_graph)
            extra["outputs"] = "graph buffers (reuse_outputs)" if reuse_outputs else "fresh tensors"
        if len(samples) == 1:
            sweeps = samples[0]
            fn = lambda: rt.predict(sweeps)  # noqa: E731
        elif hasattr(rt, "predict_many"):
            fn = lambda: rt.predict_many(samples)  # noqa: E731
        else:
            fn = None
        if fn is not None:
            fn.runtime = rt  # for the CUDA stage pass (run_group)
            decoys = decoy_samples(samples)
            fn.decoy = lambda: rt.predict_many(decoys)  # noqa: E731  (run_group's checked frame)
            return fn, extra
        extra["note"] = "Runtime has no predict_many: voxelize per sample + predict_bev"

        def many():  # the same stages, timed as predict_many would (voxelize then the rest)
            t0 = time.perf_counter()
            with torch.inference_mode():
                bev = voxelize_batch(samples, device)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            vox = (time.perf_counter() - t0) * 1e3
            pred = rt.predict_bev(bev)
            pred.timings_ms = {"voxelize": vox, **pred.timings_ms}
            return pred
        many.runtime = rt
        return many, extra
    model = reference_model(models, name, spec.dtype, device)
    ref = reference_fn(model, name)
    if spec.kind == "eager":
        def eager():
            with torch.inference_mode():
                return ref(voxelize_batch(samples, device))
        return eager, extra
    # torch.compile: one fresh compilation per (model, dtype, batch), static shapes.
    import torch._inductor.config as inductor_config
    inductor_config.freezing = device.type == "cpu"
    mode = COMPILE_MODES[spec.impl] if device.type == "cuda" else None
    comp = torch.compile(ref, mode=mode, dynamic=False)
    graphs = device.type == "cuda" and spec.impl == "torch_compile"

    def compiled():
        bev = voxelize_batch(samples, device)
        if graphs:  # a new step: the previous replay's outputs may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        with torch.no_grad():
            return comp(bev)
    from torch._dynamo.utils import counters
    before = (counters["stats"]["unique_graphs"], counters["inductor"]["cudagraph_skips"])
    t0 = time.perf_counter()
    with _deadline(compile_timeout):
        compiled()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    extra["compile_s"] = time.perf_counter() - t0
    extra["compile_mode"] = mode or "default+freezing"
    # Graph breaks make several graphs; a graph Inductor would not put in a CUDA graph is a skip
    # (then "torch_compile" is not what its name says: visible here and in the log).
    extra["graphs"] = counters["stats"]["unique_graphs"] - before[0]
    if graphs:
        extra["cudagraph_skips"] = counters["inductor"]["cudagraph_skips"] - before[1]
    return compiled, extra


# -- outputs and correctness -------------------------------------------------------------------
def outputs(out) -> tuple[torch.Tensor, ...]:
    """(displacement, keep_mask, increments, class_logits, state_logits) on the CPU, from a
    Prediction or a reference tuple."""
    if isinstance(out, tuple):
        parts = out[:5]
    else:
        parts = (out.displacement, out.keep_mask, out.increments, out.category_logits, out.state_logits)
    return tuple(t.detach().cpu().clone() if t.dtype == torch.bool else t.detach().float().cpu().clone()
                 for t in parts)


def _maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max()) if a.numel() else 0.0


def compare(out: tuple[torch.Tensor, ...], ref: tuple[torch.Tensor, ...]) -> dict:
    """max |displacement difference| (as output: masked by keep), the same where both keep, the
    unmasked cumulative motion (cumsum of the increments: meaningful when the masks keep few cells,
    as with random weights), the logits, and the keep-mask disagreements."""
    disp, keep, inc, cls, st = out
    rdisp, rkeep, rinc, rcls, rst = ref
    if disp.shape != rdisp.shape or keep.shape != rkeep.shape:
        return {"correctness_error": f"shape {tuple(disp.shape)} vs reference {tuple(rdisp.shape)}"}
    diff = (disp - rdisp).abs()
    both = (keep & rkeep)[:, None, None].expand_as(diff)
    rcum = rinc.double().cumsum(1)
    return {"max_abs_disp_diff": float(diff.max()) if diff.numel() else 0.0,
            "max_abs_disp_diff_kept": float(diff[both].max()) if both.any() else 0.0,
            "max_abs_motion_diff": _maxdiff(inc.double().cumsum(1), rcum),
            "max_abs_motion_ref": float(rcum.abs().max()) if rcum.numel() else 0.0,
            "max_abs_logit_diff": max(_maxdiff(cls, rcls), _maxdiff(st, rst)),
            "keep_mismatch": int((keep != rkeep).sum()), "cells": int(rkeep.numel()),
            "kept_ref": int(rkeep.sum())}


def reference_outputs(models: Models, name: str, inputs, batch: int, device: torch.device):
    """The fp32 eager reference (TF32 off) of every sample of the batch, at batch 1 (a repeated
    sample is computed once), concatenated."""
    _set_tf32(False)
    model = reference_model(models, name, "fp32", device)
    ref = reference_fn(model, name)
    per: dict[int, tuple] = {}
    for i in range(batch):
        k = i % len(inputs)
        if k not in per:
            with torch.inference_mode():
                per[k] = outputs(ref(voxelize_batch([inputs[k]], device)))
    del model, ref
    return tuple(torch.cat([per[i % len(inputs)][j] for i in range(batch)]) for j in range(5))


# -- rows -------------------------------------------------------------------------------------------
def _row(base: dict, ms: list[float] | None, batch: int, peak: float | None) -> dict:
    r = {**base, "median_ms": None, "p90_ms": None, "p99_ms": None, "throughput": None,
         "peak_mem_mb": peak, "frames": 0}
    if ms:
        s = summarize(ms)
        r.update(s)
        r["frames"] = s["runs"]
        r["throughput"] = batch / (s["median_ms"] * 1e-3) if s["median_ms"] > 0 else None
    return r


def _stage_rows(base: dict, stages: list[dict], batch: int) -> list[dict]:
    rows = []
    for k in dict.fromkeys(k for d in stages for k in d):
        vals = [d[k] for d in stages if k in d]
        r = _row({**base, "stage": k}, vals, batch, None)
        r["throughput"] = None  # a stage has no throughput of its own
        rows.append(r)
    return rows


def _err(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"[:300]


class Guard:
    """Wraps a frame callable for the interleaved CPU rounds: the first exception is kept and
    the callable becomes a no-op, so the other implementations' rounds go on."""

    def __init__(self, fn, stages: list | None):
        self.fn, self.stages, self.error, self.last = fn, stages, None, None

    def __call__(self):
        if self.error is not None:
            return None
        try:
            out = self.fn()
        except Exception as e:  # noqa: BLE001  (fail soft: the row carries the message)
            self.error = _err(e)
            return None
        if self.stages is not None and hasattr(out, "timings_ms"):
            self.stages.append(dict(out.timings_ms))
        self.last = out
        return out


def stage_pass(fn, rt, n: int, device: torch.device) -> list[dict]:
    """timings_ms of n frames (after 2 warm-ups) with rt.profile on (restored after)."""
    old, rt.profile = rt.profile, True
    try:
        for _ in range(2):
            fn()
        out = []
        for _ in range(n):
            torch.cuda.synchronize(device)
            out.append(dict(fn().timings_ms))
        return out
    finally:
        rt.profile = old


def run_group(name: str, batch: int, impls: list[Impl], models: Models, inputs, device: torch.device,
              frames: int, warmup: int, compile_timeout: float | None, verbose: bool = True,
              eager_tf32: bool = False, reuse_outputs: bool = False) -> list[dict]:
    """All implementations of one (model, batch): rows (frame + ours' stage rows). eager_tf32: the
    fp32 baselines (eager, compile) with PyTorch's default flags (cuDNN convolutions in TF32,
    matmuls not) instead of strict fp32."""
    samples = batch_samples(inputs, batch)
    rows: list[dict] = []
    try:
        ref = reference_outputs(models, name, inputs, batch, device)
    except Exception as e:  # noqa: BLE001
        ref = None
        print(f"  fp32 reference failed ({_err(e)}): no correctness figures", flush=True)
    bases = {(i.impl, i.dtype): {"name": f"frame.{name}", "impl": i.impl, "device": device.type,
                                 "dtype": i.dtype, "batch": batch} for i in impls}

    def finish(spec, ms, stages, extra, peak, last, error=None):
        base = {**bases[(spec.impl, spec.dtype)], **extra}
        if device.type == "cuda":
            base["tf32"] = _tf32_state()
            base["cudnn_benchmark"] = bool(torch.backends.cudnn.benchmark)
        r = _row(base, None if error else ms, batch, peak)
        if error:
            r["error"] = error
        elif ref is not None and last is not None:
            try:
                r.update(compare(outputs(last), ref))
            except Exception as e:  # noqa: BLE001
                r["correctness_error"] = _err(e)
        rows.append(r)
        if not error and stages:
            rows.extend(_stage_rows({k: v for k, v in base.items() if k != "graph_log"}, stages, batch))
        if verbose:
            print(f"  {spec.impl:27s} {spec.dtype:5s} b{batch}: "
                  + (f"ERROR {error}" if error else f"median {r['median_ms']:.3f} ms")
                  + (f" (compile {extra['compile_s']:.1f} s)" if "compile_s" in extra else ""),
                  flush=True)

    if device.type == "cuda":
        for spec in impls:  # one at a time: own peak memory, nothing else resident
            fn = out = None
            stages: list[dict] = []
            extra: dict = {}
            try:
                _set_tf32(eager_tf32 and spec.kind != "ours" and spec.dtype == "fp32", matmul=False)
                if spec.kind == "compile":
                    torch._dynamo.reset()  # nothing of the previous compilation stays resident
                fn, extra = build(spec, name, models, samples, device, compile_timeout, reuse_outputs)
                gc.collect()
                torch.cuda.synchronize(device)
                torch.cuda.reset_peak_memory_stats(device)
                for _ in range(warmup):
                    out = fn()
                decoy = getattr(fn, "decoy", None)
                if decoy is not None:  # the checked frame follows frames of another input
                    out = None  # (decoy_samples: unwritten outputs would hold the decoy's values)
                    for _ in range(2):
                        decoy()
                    out = fn()
                torch.cuda.synchronize(device)
                last, out = outputs(out), None
                gc.collect()
                gc.disable()
                try:
                    def frame():
                        p = fn()
                        if hasattr(p, "timings_ms"):
                            stages.append(dict(p.timings_ms))
                    ms = time_fn(frame, frames, 0, device)
                finally:
                    gc.enable()
                peak = torch.cuda.max_memory_allocated(device) / 2**20
                rt = getattr(fn, "runtime", None)
                if rt is not None and hasattr(rt, "profile"):
                    # Runtime(profile=False) does not synchronise between stages, so the timed
                    # frames' timings_ms are host times; the stage rows come from a separate pass
                    # with profile on (a synchronise after each stage), not from the timed frames.
                    stages = stage_pass(fn, rt, min(frames, 50), device)
                    extra["stage_timing"] = "profile pass (synchronised per stage)"
                elif rt is not None:
                    extra["stage_timing"] = "timed frames (Runtime synchronises per stage)"
                if rt is not None and getattr(rt, "graph_log", None):
                    extra["graph_log"] = list(rt.graph_log)[-5:]
                finish(spec, ms, stages, extra, peak, last)
            except (Exception, CompileTimeout) as e:  # noqa: BLE001
                if verbose and not isinstance(e, CompileTimeout):
                    traceback.print_exc(limit=3)
                finish(spec, None, None, extra, None, None, _err(e))
            finally:
                fn = out = None
                if spec.kind == "compile":
                    torch._dynamo.reset()
                gc.collect()
                with contextlib.suppress(Exception):
                    torch.cuda.synchronize(device)
                    torch.cuda.empty_cache()
        return rows
    # CPU: build all, then alternating rounds. One dynamo reset per group, not per compilation:
    # a reset would drop the compiled code of the group's earlier torch_compile rows.
    if any(s.kind == "compile" for s in impls):
        torch._dynamo.reset()
    fns: dict[str, Guard] = {}
    specs: dict[str, Impl] = {}
    extras: dict[str, dict] = {}
    stage_lists: dict[str, list] = {}
    for spec in impls:
        key = f"{spec.impl}|{spec.dtype}"
        try:
            fn, extras[key] = build(spec, name, models, samples, device, compile_timeout, reuse_outputs)
        except (Exception, CompileTimeout) as e:  # noqa: BLE001
            finish(spec, None, None, {}, None, None, _err(e))
            continue
        stage_lists[key] = [] if spec.kind == "ours" else None
        fns[key], specs[key] = Guard(fn, stage_lists[key]), spec
    if fns:
        gc.collect()
        gc.disable()
        try:
            samples_ms = time_interleaved(fns, frames, warmup, device)
        finally:
            gc.enable()
        for key, g in fns.items():
            st = stage_lists[key]
            finish(specs[key], samples_ms[key], st[-frames:] if st else None, extras[key], None,
                   g.last, g.error)
    return rows


def run(threads: int | None = 2, repeats: int | None = None, quick: bool = False, device: str = "cpu",
        models=MODELS, batches=(1, 8), impls: str | None = None, compile_: bool = True,
        compile_dtypes=None, compile_timeout: float | None = 300.0, warmup: int | None = None,
        checkpoint: str | None = None, inputs: list[str] | None = None, verbose: bool = True,
        on_group: Callable[[list[dict]], None] | None = None, cudnn_benchmark: bool = True,
        eager_tf32: bool = False, reuse_outputs: bool = False) -> list[dict]:
    """Rows of every (model, batch, impl). repeats: timed frames (default 200 CUDA, 20 CPU; quick:
    50 / 5). Also the suite's entry point (run(threads, repeats, quick, device=...))."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but torch sees no CUDA device")
    if threads:
        torch.set_num_threads(threads)
    cuda = dev.type == "cuda"
    if cuda:  # as bench_kernels.py: cuDNN picks its fastest algorithms (during the warm-up)
        torch.backends.cudnn.benchmark = cudnn_benchmark
    frames = repeats or ((50 if quick else 200) if cuda else (5 if quick else 20))
    if warmup is None:
        warmup = (10 if quick else 20) if cuda else (1 if quick else 2)
    if cuda:
        warmup = max(warmup, 10)
    mdl = Models(checkpoint)
    if mdl.loaded is not None:
        models = [mdl.kind]
    specs = select_impls(default_impls(dev.type, compile_dtypes), impls, dev.type)
    if not compile_:
        specs = [s for s in specs if s.kind != "compile"]
    data = load_inputs(inputs)
    rows = []
    for name in models:
        for b in batches:
            if verbose:
                print(f"frame.{name} batch {b} on {dev.type}: {len(specs)} implementations, "
                      f"{warmup} warm-up + {frames} timed frames", flush=True)
            rows += run_group(name, b, specs, mdl, data, dev, frames, warmup, compile_timeout, verbose,
                              eager_tf32, reuse_outputs)
            if on_group:
                on_group(rows)
    return rows


# -- reporting ---------------------------------------------------------------------------------------
def _f(v, spec=".3f", none="-"):
    return none if v is None else format(v, spec)


def frame_rows(rows):
    return [r for r in rows if "stage" not in r and str(r.get("name", "")).startswith("frame.")]


def _label(r: dict) -> str:
    return r["impl"] if r["impl"].startswith(("ours_", "torch_eager_")) else f"{r['impl']}({r['dtype']})"


def ratio_lines(rows: list[dict]) -> list[str]:
    """For every ours row: each baseline's median / ours' median, same (model, batch) and same run
    (the "run" of the JSON records: rows merged by --report from several calls are not mixed)."""
    fr = [r for r in frame_rows(rows) if r.get("median_ms")]
    out = []
    for o in (r for r in fr if r["impl"].startswith("ours_")):
        base = [r for r in fr if r["name"] == o["name"] and r["batch"] == o["batch"]
                and not r["impl"].startswith("ours_") and r.get("run") == o.get("run")]
        if base:
            out.append(f"{o['name']} b{o['batch']} {o['impl']} ({o['median_ms']:.3f} ms) is "
                       + ", ".join(f"{b['median_ms'] / o['median_ms']:.2f}x {_label(b)}" for b in base))
    return out


def correctness_lines(rows: list[dict]) -> list[str]:
    out = []
    for r in frame_rows(rows):
        if "keep_mismatch" in r:
            out.append(f"{r['name']} b{r['batch']} {_label(r)}: max|d disp| {r['max_abs_disp_diff']:.3g} "
                       f"(kept by both {r['max_abs_disp_diff_kept']:.3g}; unmasked motion "
                       f"{r['max_abs_motion_diff']:.3g} of max {r['max_abs_motion_ref']:.3g} m), "
                       f"max|d logit| {r['max_abs_logit_diff']:.3g}, keep mismatch "
                       f"{r['keep_mismatch']} of {r['cells']} cells (reference keeps {r['kept_ref']})")
        elif r.get("correctness_error"):
            out.append(f"{r['name']} b{r['batch']} {_label(r)}: {r['correctness_error']}")
    return out


def _find(fr, name, batch, impl, dtype=None, run=None):
    """The matching row, of the same run as `run` where there is one (else the last)."""
    hits = [r for r in fr if r["name"] == name and r["batch"] == batch and r["impl"] == impl
            and (dtype is None or r["dtype"] == dtype)]
    same = [r for r in hits if r.get("run") == run]
    return (same or hits or [None])[-1]


def _pair(fr, name, batch, ours_impl, impl, dtype=None):
    """(ours row, baseline row, same_run): a pair from one run where any run has both."""
    for o in reversed([r for r in fr if r["name"] == name and r["batch"] == batch and r["impl"] == ours_impl]):
        b = _find(fr, name, batch, impl, dtype, o.get("run"))
        if b is not None and b.get("run") == o.get("run"):
            return o, b, True
    o, b = _find(fr, name, batch, ours_impl), _find(fr, name, batch, impl, dtype)
    return o, b, False


def goal_lines(rows: list[dict], goal_precision: str = "fp16") -> list[str]:
    """The goal checks of issue 6 on the rows' device."""
    fr = [r for r in frame_rows(rows) if r.get("median_ms")]
    devs = {r["device"] for r in frame_rows(rows)}
    out = []
    if "cuda" in devs:
        fc = [r for r in fr if r["device"] == "cuda"]
        for name, goal in GOAL_MS.items():
            o = _find(fc, f"frame.{name}", 1, f"ours_{goal_precision}")
            if o is None:
                out.append(f"goal frame.{name} b1 ours_{goal_precision} <= {goal} ms: not measured")
                continue
            ok = o["median_ms"] <= goal
            out.append(f"goal frame.{name} b1 ours_{goal_precision} <= {goal} ms: "
                       f"{o['median_ms']:.3f} ms, {'met' if ok else 'NOT met'}")
            for impl, factor in GOAL_VS.items():
                o2, b, same = _pair(fc, f"frame.{name}", 1, f"ours_{goal_precision}", impl,
                                    goal_precision if impl == "torch_compile" else None)
                if b is None:
                    out.append(f"goal frame.{name} b1 ours_{goal_precision} >= {factor:g}x {impl}: not measured")
                    continue
                x = b["median_ms"] / o2["median_ms"]
                out.append(f"goal frame.{name} b1 ours_{goal_precision} >= {factor:g}x {_label(b)}: "
                           f"{x:.2f}x, {'met' if x >= factor else 'NOT met'}"
                           + ("" if same else " (ours and the baseline from different runs)"))
    if "cpu" in devs:
        fc = [r for r in fr if r["device"] == "cpu"]
        for o in (r for r in fc if r["impl"] in ("ours_fp32", "ours_bf16")):
            b = _find(fc, o["name"], o["batch"], "torch_compile", o["dtype"], o.get("run"))
            if b is None:
                out.append(f"goal {o['name']} b{o['batch']} {o['impl']} faster than torch_compile "
                           f"({o['dtype']}): not measured")
                continue
            x = b["median_ms"] / o["median_ms"]
            out.append(f"goal {o['name']} b{o['batch']} {o['impl']} faster than torch_compile "
                       f"({o['dtype']}, freezing): {x:.2f}x, {'met' if x > 1 else 'NOT met'}")
    return out


TABLE_COLS = ("frame", "batch", "stage", "impl", "dtype", "median ms", "p90 ms", "p99 ms",
              "samples/s", "peak MB", "compile s", "frames")


def _cells(r: dict) -> list[str]:
    if r.get("error"):
        return [r["name"].split(".", 1)[1], str(r["batch"]), r.get("stage", "-"), r["impl"], r["dtype"],
                "ERROR: " + r["error"], "", "", "", "", _f(r.get("compile_s"), ".1f"), "0"]
    return [r["name"].split(".", 1)[1], str(r["batch"]), r.get("stage", "-"), r["impl"], r["dtype"],
            _f(r["median_ms"]), _f(r["p90_ms"]), _f(r["p99_ms"]), _f(r["throughput"], ".1f"),
            _f(r["peak_mem_mb"], ".0f"), _f(r.get("compile_s"), ".1f"), str(r["frames"])]


def format_table(rows: list[dict]) -> str:
    recs = [r for r in rows if str(r.get("name", "")).startswith("frame.")]
    ok = [list(TABLE_COLS)] + [_cells(r) for r in recs if not r.get("error")]
    widths = [max(len(c[i]) for c in ok) for i in range(len(TABLE_COLS))]

    def line(c):
        return " ".join(v.ljust(w) if i < 5 else v.rjust(w) for i, (v, w) in enumerate(zip(c, widths)))
    lines = [line(ok[0])]
    for r in recs:
        c = _cells(r)
        lines.append(line(c[:5] + [""] * 7)[:sum(widths[:5]) + 5] + c[5] if r.get("error") else line(c))
    return "\n".join(lines)


def markdown(rows: list[dict], env: dict, command: str, goal_precision: str = "fp16") -> str:
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"## Whole frames end to end (`{command}`, git {env.get('git')}, {when})", "",
             "Raw points of the bundled nuScenes frame (batch 8: repeated unless --inputs) -> "
             "voxelize -> model -> post-processing; outputs on the device. "
             + ", ".join(f"{k} {env[k]}" for k in ("gpu", "driver", "cuda", "cudnn", "torch", "cpu", "threads",
                                            "host_malloc")
                         if k in env) + ".", "",
             "| " + " | ".join(TABLE_COLS) + " |", "|" + "---|" * 5 + "---:|" * (len(TABLE_COLS) - 5)]
    for r in (r for r in rows if str(r.get("name", "")).startswith("frame.")):
        c = _cells(r)
        lines.append("| " + " | ".join(c) + " |")
    for title, part in (("Speed-ups (baseline median / ours)", ratio_lines(rows)),
                        ("Correctness against the fp32 eager reference", correctness_lines(rows)),
                        ("Goals of issue 6", goal_lines(rows, goal_precision))):
        if part:
            lines += ["", f"{title}:", ""] + [f"- {p}" for p in part]
    return "\n".join(lines) + "\n"


def report(rows: list[dict], env: dict | None, goal_precision: str = "fp16") -> None:
    if env:
        print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(format_table(rows))
    for title, part in (("speed-up (baseline / ours)", ratio_lines(rows)),
                        ("correctness vs fp32 eager", correctness_lines(rows)),
                        ("goals (issue 6)", goal_lines(rows, goal_precision))):
        if part:
            print(f"\n{title}:")
            print("\n".join("  " + p for p in part))
    for r in frame_rows(rows):
        if r.get("note"):
            print(f"note {r['name']} b{r['batch']} {r['impl']}: {r['note']}")
        if "compile_s" in r:
            print(f"compile {r['name']} b{r['batch']} {_label(r)} ({r.get('compile_mode')}): "
                  f"{r['compile_s']:.1f} s, {r.get('graphs')} graph(s)"
                  + (f", {r['cudagraph_skips']} CUDA-graph skip(s)" if "cudagraph_skips" in r else ""))
        if r.get("graph_log"):
            print(f"graph log {r['name']} b{r['batch']} {r['impl']}: " + " | ".join(map(str, r["graph_log"])))


def read_records(paths: list[str]) -> tuple[list[dict], dict | None]:
    rows, env = [], None
    for p in paths:
        for r in json.loads(Path(p).read_text()):
            if r.get("name") == "environment":
                env = env or r.get("env")
            else:
                rows.append(r)
    return rows, env


def _markdown_path(arg: str, env: dict) -> Path:
    if arg == "auto":
        from priormotion_rt import kernel_report as KR
        return KR.results_path(env, Path(__file__).resolve().parents[1])
    return Path(arg)


def _append_markdown(where: str, rows: list[dict], env: dict, command: str, goal_precision) -> None:
    path = _markdown_path(where, env)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write("\n" + markdown(rows, env, command, goal_precision))
    print(f"appended to {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    ap.add_argument("--models", default=",".join(MODELS), help="motionnet,priormotion")
    ap.add_argument("--batches", default="1,8", help="batch sizes, comma list")
    ap.add_argument("--impls", help="comma list: ours_fp16, torch_eager_fp32, torch_compile, "
                                    "torch_compile_nocudagraphs, ... or ours / eager / compile "
                                    "(default: all of the device)")
    ap.add_argument("--compile-dtypes", help="precisions of the torch_compile rows (default: fp16 "
                                             "on CUDA, fp32,bf16 on CPU)")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch_compile rows")
    ap.add_argument("--compile-timeout", type=float, default=300.0,
                    help="seconds for one compilation (first call incl. autotuning); 0: no limit")
    ap.add_argument("--frames", type=int, default=None,
                    help="timed frames per impl (default 200 CUDA, 20 CPU; --quick 50 / 5)")
    ap.add_argument("--warmup", type=int, default=None,
                    help="untimed frames first (default 20 CUDA (at least 10), 2 CPU)")
    ap.add_argument("--no-cudnn-benchmark", action="store_true",
                    help="CUDA: leave torch.backends.cudnn.benchmark off (default: on for every impl)")
    ap.add_argument("--eager-tf32", action="store_true",
                    help="CUDA: the fp32 baselines with PyTorch's default flags (cuDNN convolutions "
                         "in TF32) instead of strict fp32 (the row's tf32 field says which)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: 2 on CPU)")
    ap.add_argument("--host-malloc", choices=("retain", "system"), default=None,
                    help="CPU: the host allocator mode (pm.Runtime's host_malloc), applied before any "
                         "row so that every impl runs under it (default: $PRIORMOTION_HOST_MALLOC, else "
                         "retain)")
    ap.add_argument("--reuse-outputs", action="store_true",
                    help="ours on CUDA return the captured graph's output buffers (pm.Runtime("
                         "reuse_outputs=True)), as torch_compile's CUDA-graph mode, not fresh tensors")
    ap.add_argument("--quick", action="store_true", help="fewer frames")
    ap.add_argument("--checkpoint", help="a MotionNet or PriorMotion checkpoint instead of random weights")
    ap.add_argument("--inputs", nargs="+", help=".npz files with points_0..4 (5 sweeps) cycled over the "
                                                "batch (default: the bundled nuScenes frame)")
    ap.add_argument("--goal-precision", default="fp16", help="ours' precision in the CUDA goal checks")
    ap.add_argument("--json", help="write the records (a list; first the environment record)")
    ap.add_argument("--append", action="store_true", help="--json: add to the file's records")
    ap.add_argument("--markdown", help="append a markdown section to FILE ('auto': bench/results/<device>.md)")
    ap.add_argument("--report", nargs="+", metavar="JSON",
                    help="no run: print (and --markdown) the tables and goals of saved --json files")
    args = ap.parse_args(argv)
    command = "bench/bench_e2e.py " + " ".join(sys.argv[1:] if argv is None else argv)

    if args.report:
        rows, env = read_records(args.report)
        report(rows, env, args.goal_precision)
        if args.markdown:
            _append_markdown(args.markdown, rows, env or environment(), command, args.goal_precision)
        return 0

    dev = torch.device(args.device)
    threads = args.threads if args.threads is not None else (2 if dev.type == "cpu" else None)
    try:
        batches = [int(b) for b in args.batches.split(",") if b.strip()]
    except ValueError:
        ap.error(f"--batches must be integers, got {args.batches!r}")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    for m in models:
        if m not in MODELS:
            ap.error(f"unknown model {m!r}; choose from {MODELS}")
    if args.device.startswith("cpu"):  # process-wide: every row (ours and the baselines) runs under it
        from priormotion_rt import _native
        _native.host_malloc(args.host_malloc)
    env = environment()  # records the host_malloc state
    run_id = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    old = []
    if args.json and args.append and Path(args.json).exists():
        old = [r for r in json.loads(Path(args.json).read_text()) if r.get("name") != "environment"]

    def write_json(rows: list[dict]) -> int:  # after every (model, batch): a killed run keeps those
        for r in rows:
            r.setdefault("run", run_id)
        recs = [{"name": "environment", "env": env, "command": command, "run": run_id,
                 "inputs": args.inputs or [str(SAMPLE)]}] + old + rows
        tmp = Path(str(args.json) + ".tmp")
        tmp.write_text(json.dumps(recs, indent=1, default=str))
        tmp.replace(args.json)
        return len(recs)
    try:
        rows = run(threads, args.frames, args.quick, args.device, models, batches, args.impls,
                   not args.no_compile, args.compile_dtypes.split(",") if args.compile_dtypes else None,
                   args.compile_timeout, args.warmup, args.checkpoint, args.inputs,
                   on_group=write_json if args.json else None,
                   cudnn_benchmark=not args.no_cudnn_benchmark, eager_tf32=args.eager_tf32,
                   reuse_outputs=args.reuse_outputs)
    except (ValueError, RuntimeError) as e:  # bad options, no CUDA device
        print(f"error: {e}", file=sys.stderr)
        return 2
    print()
    report(rows, env, args.goal_precision)
    if args.json:
        print(f"wrote {write_json(rows)} records to {args.json}")
    if args.markdown:
        _append_markdown(args.markdown, rows, env, command, args.goal_precision)
    return 0


if __name__ == "__main__":
    sys.exit(main())
