# SPDX-License-Identifier: Apache-2.0
"""Where an end-to-end CUDA frame's wall time goes, on one clock: host and GPU.

`pm.Runtime.predict` from raw points (bench_e2e's ours_* row) under torch.profiler, with the CPU
and CUDA activities on the profiler's one timeline. Per frame (a `record_function` around
predict + synchronize):

  to launch     frame start -> the start of the graph launch (cudaGraphLaunch): rt.predict's
                Python, the argument checks, the host binning into the mapped buffer
  launch call   the launch call's own host time
  launch->gpu   the launch's start -> the first GPU activity of the frame: how long the GPU
                waits for work once the host has asked
  gpu span      first GPU activity start -> last GPU activity end
  gpu->host     last GPU activity end -> frame end: the synchronize's wake-up and the return

The profiler adds its own host time (each CUDA API call is recorded), so the host rows are upper
bounds; the GPU span is the traced replay. Medians and p90 over --frames.

    python tools/gpu_frame_timeline.py --model priormotion --frames 50
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parents[1] / "bench")]
import priormotion_rt as pm  # noqa: E402
from bench_e2e import Models, load_inputs  # noqa: E402

GPU_CATS = ("kernel", "gpu_memset", "gpu_memcpy")
LAUNCH_NAMES = ("cudaGraphLaunch", "cudaGraphLaunch_v10000")


def _stats(v: list[float]) -> str:
    s = sorted(v)
    return f"median {statistics.median(s):8.1f}  p90 {s[int(0.9 * (len(s) - 1))]:8.1f} us"


def frame_parts(events: list[dict]) -> list[dict[str, float]]:
    """Split a chrome trace's events into the per-frame parts named in the module docstring."""
    frames = sorted((e for e in events if e.get("ph") == "X" and e.get("name") == "pmrt_frame"),
                    key=lambda e: e["ts"])
    gpu = sorted((e["ts"], e["ts"] + e.get("dur", 0.0)) for e in events
                 if e.get("ph") == "X" and e.get("cat") in GPU_CATS)
    launches = sorted((e["ts"], e.get("dur", 0.0)) for e in events
                      if e.get("ph") == "X" and e.get("name") in LAUNCH_NAMES)
    out = []
    for f in frames:
        t0, t1 = f["ts"], f["ts"] + f["dur"]
        g = [(s, e) for s, e in gpu if t0 <= s <= t1]
        ln = [(s, d) for s, d in launches if t0 <= s <= t1]
        if not g or not ln:
            continue
        g0, g1 = g[0][0], max(e for _, e in g)
        l0, ld = ln[0]
        out.append({"to launch": l0 - t0, "launch call": ld, "launch->gpu": g0 - l0,
                    "gpu span": g1 - g0, "gpu->host": t1 - g1, "frame": t1 - t0})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="priormotion", choices=["motionnet", "priormotion"])
    ap.add_argument("--precision", default="fp16")
    ap.add_argument("--frames", type=int, default=50)
    a = ap.parse_args(argv)
    from torch.profiler import ProfilerActivity, profile, record_function
    dev = torch.device("cuda")
    sweeps = load_inputs(None)[0]
    rt = pm.Runtime(Models().get(a.model), device=dev, precision=a.precision)
    for _ in range(20):
        rt.predict(sweeps)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(a.frames):
            torch.cuda.synchronize()
            with record_function("pmrt_frame"):
                rt.predict(sweeps)
                torch.cuda.synchronize()
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        prof.export_chrome_trace(f.name)
        events = json.load(open(f.name)).get("traceEvents", [])
    parts = frame_parts(events)
    print(f"{a.model} {a.precision} b1 on {torch.cuda.get_device_name(dev)}: {len(parts)} of {a.frames} "
          f"traced frames with a graph launch and GPU work")
    if not parts:
        names = sorted({e.get('name') for e in events if e.get('cat') == 'cuda_runtime'})
        print("  no frame had both; CUDA runtime calls seen:", ", ".join(map(str, names))[:2000])
        return 1
    for k in parts[0]:
        print(f"  {k:<12} {_stats([p[k] for p in parts])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
