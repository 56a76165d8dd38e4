# SPDX-License-Identifier: Apache-2.0
"""Where the host time of an end-to-end CUDA frame goes (`pm.Runtime.predict` from raw points).

Session 5 on an H200 (bench/results/nvidia-h200.md): the end-to-end frame (bench_e2e.py) was
0.15 ms (MotionNet b1) to 0.64 ms (PriorMotion b8) longer than its two synchronised stage rows
(`voxelize` + `frame`) added up. This splits one frame, with perf_counter, into what the runtime
does in order, each phase run on its own over the same frames:

  python      rt.predict's own Python: argument checks and conversion of the sweeps
              (check_sweeps), the flag context, the Prediction (the engine call replaced by a
              stub returning the last outputs)
  pack        the engine's voxelize without a synchronize: the host points binned into the
              pinned buffer of cell offsets (voxel_cells on the intra-op threads; or, with
              PRIORMOTION_STAGING=points, their x, y, z packed), the copy and the mark (or
              voxel_scatter) launches enqueued (host time to return)
  pack+sync   the same, then synchronize: the whole staging until the grid is on the device
  run_points  the engine's run_points without a synchronize (pack + enqueue of the copy, the
              scatter and the graph replay: host time to return)
  sync        run_points then synchronize: the whole frame as bench_e2e times it minus Python
  predict     rt.predict + synchronize (bench_e2e's row)

and repeats `pack` for each --threads value (the pack's fork-join over intra-op threads). Medians
and p90 over --frames, in ms. Then `in situ`: rt.predict itself, its engine call wrapped to take
the time at its entry and exit, split into before the engine call (rt.predict's Python up to it),
the call (host time to return), after it (to the Prediction) and the synchronize; and with
--torch-profile the predict row's host operators and CUDA runtime calls by self CPU time
(torch.profiler), to see what the frame's host time is made of.

    python tools/gpu_e2e_breakdown.py --model motionnet --batch 1 --threads 16,4,1
    python tools/gpu_e2e_breakdown.py --device cpu --frames 5      # functional check here
"""
from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parents[1] / "bench")]
import priormotion_rt as pm  # noqa: E402
from priormotion_rt.ops.voxel_scatter import check_sweeps  # noqa: E402
from bench_e2e import Models, batch_samples, load_inputs  # noqa: E402


def _stats(ms: list[float]) -> str:
    s = sorted(ms)
    return f"median {statistics.median(s):7.3f}  p90 {s[int(0.9 * (len(s) - 1))]:7.3f} ms"


def _time(fn, frames: int, sync) -> list[float]:
    for _ in range(max(3, frames // 10)):  # warm-up
        fn()
        sync()
    out = []
    gc.disable()
    try:
        for _ in range(frames):
            sync()
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
    finally:
        gc.enable()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--model", default="motionnet", choices=["motionnet", "priormotion"])
    ap.add_argument("--precision", default=None, help="default: fp16 on CUDA, fp32 on the CPU")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", default="", help="comma list of intra-op thread counts for 'pack'")
    ap.add_argument("--torch-profile", type=int, default=0, metavar="N",
                    help="also profile N predict frames with torch.profiler (top host entries)")
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    prec = a.precision or ("fp16" if dev.type == "cuda" else "fp32")
    samples = batch_samples(load_inputs(None), a.batch)
    rt = pm.Runtime(Models().get(a.model), device=dev, precision=prec)
    # The engine the runtime sends raw points to; on the CPU (no such path) the plan itself.
    eng = rt._points_engine(0) if dev.type == "cuda" else None
    eng = eng or (rt.plan if a.model == "motionnet" else rt.pm_engine)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    staged = [check_sweeps(list(sw)) for sw in samples]
    pts = [p for p, _ in staged]

    def predict():
        with torch.inference_mode():
            return rt.predict(samples[0]) if a.batch == 1 else rt.predict_many(samples)

    with torch.inference_mode():
        last = eng.run_points(pts, None)

    class Stub:  # the engine call replaced: the runtime's Python alone
        def run_points(self, p, t, *copy_outputs):
            return last

    def python_only():
        with torch.inference_mode():
            return rt._predict_points(Stub(), samples, None)

    def pack():
        with torch.inference_mode():
            return eng.voxelize(pts, None)

    def pack_sync():
        pack()
        sync()

    def run_points():
        with torch.inference_mode():
            return eng.run_points(pts, None)

    def run_sync():
        run_points()
        sync()

    print(f"{a.model} {prec} batch {a.batch} on {dev} "
          f"({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}), "
          f"{sum(len(p) for s in pts for p in s)} points, {torch.get_num_threads()} intra-op threads, "
          f"{a.frames} frames")
    rows = [("python", python_only), ("pack", pack), ("pack+sync", pack_sync), ("run_points", run_points),
            ("sync", run_sync), ("predict", lambda: (predict(), sync()))]
    for name, fn in rows:
        print(f"  {name:<12} {_stats(_time(fn, a.frames, sync))}")
    before = torch.get_num_threads()
    for n in [int(v) for v in a.threads.split(",") if v]:
        torch.set_num_threads(n)
        print(f"  pack, {n:>2} threads {_stats(_time(pack, a.frames, sync))}")
    torch.set_num_threads(before)
    _in_situ(rt, eng, predict, a.frames, sync)
    if a.torch_profile:
        _torch_profile(predict, a.torch_profile, sync, dev)
    return 0


def _in_situ(rt, eng, predict, frames: int, sync) -> None:
    """rt.predict as bench_e2e times it, split at its engine call's entry and exit."""
    marks: dict[str, float] = {}

    class Timed:  # the engine, its run_points timed
        def run_points(self, *args):
            marks["enter"] = time.perf_counter()
            out = eng.run_points(*args)
            marks["exit"] = time.perf_counter()
            return out

    rt._points_engine = lambda samples: Timed()  # instance attribute: this runtime only
    parts: dict[str, list[float]] = {k: [] for k in ("before call", "call", "after call", "sync", "total")}
    gc.disable()
    try:
        for i in range(frames + max(3, frames // 10)):
            sync()
            t0 = time.perf_counter()
            predict()
            t1 = time.perf_counter()
            sync()
            t2 = time.perf_counter()
            if i < max(3, frames // 10):
                continue  # warm-up
            for k, v in (("before call", marks["enter"] - t0), ("call", marks["exit"] - marks["enter"]),
                         ("after call", t1 - marks["exit"]), ("sync", t2 - t1), ("total", t2 - t0)):
                parts[k].append(v * 1e3)
    finally:
        gc.enable()
        del rt._points_engine
    print("  in situ (rt.predict, its engine call timed at entry and exit):")
    for k, ms in parts.items():
        print(f"    {k:<12} {_stats(ms)}")


def _torch_profile(predict, frames: int, sync, dev) -> None:
    from torch.profiler import ProfilerActivity, profile
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    for _ in range(5):
        predict()
        sync()
    with profile(activities=acts) as prof:
        for _ in range(frames):
            predict()
            sync()
    print(f"  torch.profiler over {frames} predict frames (self CPU time, top 25):")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25, max_name_column_width=60))


if __name__ == "__main__":
    sys.exit(main())
