# SPDX-License-Identifier: Apache-2.0
"""The main job as a benchmark: one real nuScenes frame (the bundled sample), raw points ->
voxel scatter -> model -> post-processing, timed per stage.

Records are dicts {"name", "impl", "device", "dtype", "batch", "median_ms", "p90_ms"} (plus "stage"
for per-stage rows), the format `priormotion-rt bench --json` writes and bench/ reuses.
"""
from __future__ import annotations

import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch


def summarize(samples_ms: list[float]) -> dict[str, float]:
    a = np.asarray(samples_ms, dtype=np.float64)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()), "runs": int(a.size)}


def time_fn(fn: Callable[[], object], repeats: int, warmup: int, device: torch.device) -> list[float]:
    """Wall time of fn() in ms per call (synchronised on CUDA), after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def time_interleaved(fns: dict[str, Callable[[], object]], repeats: int, warmup: int,
                     device: torch.device) -> dict[str, list[float]]:
    """Like time_fn for several implementations, timed in alternating rounds (a, b, c, a, b, c,
    ...) so that load from other processes on a shared machine falls on all of them alike and their
    ratio stays meaningful. Returns the ms samples per name."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            out[name] += time_fn(fn, 1, 0, device)
    return out


def environment() -> dict[str, str]:
    """What a result must record: CPU/GPU, torch, CUDA, threads, git revision."""
    from priormotion_rt import build_info
    env = {"torch": torch.__version__, "cuda": str(torch.version.cuda), "threads": str(torch.get_num_threads()),
           "cpu": cpu_model(), "python": platform.python_version(), "git": git_revision(),
           "native": str(build_info().get("native"))}
    from priormotion_rt import _native
    if _native.available():  # CPU frames' host allocator mode (pm.Runtime's host_malloc)
        env["host_malloc"] = _native._C.host_malloc_state()
    if torch.cuda.is_available():
        env["gpu"] = torch.cuda.get_device_name()
        env["driver"] = gpu_driver()
        env["cudnn"] = str(torch.backends.cudnn.version())
        props = torch.cuda.get_device_properties(torch.cuda.current_device())
        env["gpu_l2_mb"] = f"{getattr(props, 'L2_cache_size', 0) / 2**20:.0f}"
    return env


def gpu_driver() -> str:
    """The NVIDIA driver version (torch does not expose it): nvidia-smi, else "unknown"."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10).stdout.split()
        return out[0] if out else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_revision() -> str:
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "-uno"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return (rev or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def frame_benchmark(runtime, sweeps: list[np.ndarray], repeats: int, warmup: int) -> list[dict]:
    """Whole-frame and per-stage rows for one Runtime on one frame of raw points."""
    stages: dict[str, list[float]] = {}

    def frame():
        pred = runtime.predict(sweeps)
        for k, v in pred.timings_ms.items():
            stages.setdefault(k, []).append(v)

    totals = time_fn(frame, repeats, warmup, runtime.device)
    base = {"name": f"frame.{runtime.kind}", "impl": f"torch_eager_{runtime.precision}",
            "device": runtime.device.type, "dtype": runtime.precision, "batch": 1}
    rows = [{**base, **summarize(totals)}]
    for stage, vals in stages.items():
        rows.append({**base, "stage": stage, **summarize(vals[warmup:])})
    return rows


SUITE = ("bench_voxel_scatter", "bench_window_attention", "bench_sgru_step", "bench_frames")
# On CUDA the per-op CPU benchmarks are replaced by bench_kernels (same record names and impls).
SUITE_CUDA = ("bench_kernels", "bench_frames")


def suite(threads: int, repeats: int | None, quick: bool, device: str,
          only: list[str] | None = None, kernels: dict | None = None) -> list[dict]:
    """Every benchmark of bench/ (a source checkout only: bench/ is not installed with the package),
    each module's run(threads, repeats, quick) -> rows; bench_frames and bench_kernels also take
    the device, bench_kernels the options in `kernels` (dtypes, ops, l2, graphs, isolate).
    `only`: these modules instead of the device's default list."""
    cpu = torch.device(device).type == "cpu"
    names = list(only) if only else list(SUITE if cpu else SUITE_CUDA)
    for name in names:
        if name not in SUITE + SUITE_CUDA:
            raise ValueError(f"unknown benchmark {name!r}; choose from {SUITE + SUITE_CUDA[:1]}")
    rows: list[dict] = []
    for name in names:
        if name == "bench_kernels":
            kwargs, n = {"device": device, **(kernels or {})}, repeats
        elif name == "bench_frames":
            kwargs, n = {"device": device}, repeats or 5
        elif not cpu:
            print(f"{name}: CPU-only (bench_kernels covers the op on {device}), skipped")
            continue
        else:
            kwargs, n = {}, repeats or (50 if quick else 100)
        mod = load_bench(name, "--suite")
        print(f"running {name} ({n or 'default'} repeats)...", flush=True)
        rows += mod.run(threads, n, quick, **kwargs)
    return rows


def load_bench(name: str, what: str = "this") -> object:
    """The module bench/<name>.py of the source checkout (bench/ is not installed with the package)."""
    import importlib.util
    bench_dir = Path(__file__).resolve().parents[1] / "bench"
    if not bench_dir.is_dir():
        raise FileNotFoundError(f"{what} needs the source checkout's bench/ folder ({bench_dir})")
    spec = importlib.util.spec_from_file_location(name, bench_dir / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # registered first, as a normal import would (dataclasses need it)
    spec.loader.exec_module(mod)
    return mod


def e2e_main(argv: list[str]) -> int:
    """`priormotion-rt bench --e2e ...`: bench/bench_e2e.py (raw points -> outputs, issue 6) with
    these arguments. Not in SUITE: its full CPU run (2 models x batch 1, 8 x 5 implementations,
    torch.compile included) takes well over the few minutes of `bench --suite --quick`."""
    return load_bench("bench_e2e", "bench --e2e").main(list(argv))


def print_rows(rows: list[dict]) -> None:
    print(f"{'name':22s} {'stage':12s} {'impl':20s} {'device':6s} {'dtype':6s} {'batch':>5s} "
          f"{'median ms':>10s} {'p90 ms':>9s} {'runs':>5s}")
    for r in rows:
        print(f"{r['name']:22s} {r.get('stage', '-'):12s} {r['impl']:20s} {r['device']:6s} "
              f"{str(r.get('dtype', '-')):6s} {r['batch']:5d} {r['median_ms']:10.3f} "
              f"{r['p90_ms']:9.3f} {r.get('runs', 0):5d}")
