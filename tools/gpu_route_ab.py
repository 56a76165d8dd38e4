# SPDX-License-Identifier: Apache-2.0
"""Paired A/B of engine routes in one process: one engine per environment, each constructed (and
its frame captured in a CUDA graph) with that environment's variables set, then rounds in which
every engine replays `--frames` frames of the bundled sample in turn, timed by CUDA events.

Why not one process per environment (tools/gpu_session.sh's MODE=envab): processes differ by
20-40 us of graph replay among themselves (cuDNN's benchmark picks other kernels for some layers,
bench/results/nvidia-h200.md sessions 25 and 29), which buries a 10-30 us route. Here both sides
share the process's cuDNN choices for every shape they share, its allocator and its clocks, and
the order of the engines alternates round by round, so drift cancels too.

    python tools/gpu_route_ab.py --envs "default;PRIORMOTION_SGRU_TERMS=op" [--model priormotion]
        [--precision fp16] [--rounds 6] [--frames 100] [--device cuda] [--json out.json]

Prints, per environment, the median and p90 GPU time of a frame over all rounds and each round's
median; per environment after the first, the paired per-round differences against the first and
how many rounds it won, and the largest |difference| of its outputs from the first's (a sanity
check: a route that changes the function shows here). Variables read at each launch rather than at
construction apply only while the engine is built and captured, which is when they are set.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import priormotion_rt as pm  # noqa: E402
from gpu_profile_engines import engines as build_engine  # noqa: E402
from priormotion_rt.pointio import load_sample  # noqa: E402


def parse_env(spec: str) -> dict[str, str]:
    """'default' or 'A=1 B=x' -> {'A': '1', 'B': 'x'}."""
    spec = spec.strip()
    if spec in ("", "default"):
        return {}
    out = {}
    for tok in spec.split():
        name, sep, value = tok.partition("=")
        if not sep or not name:
            raise SystemExit(f"--envs: expected NAME=VALUE, got {tok!r} in {spec!r}")
        out[name] = value
    return out


class env_set:
    """Sets variables for a with-block and restores the previous values after it."""

    def __init__(self, values: dict[str, str]):
        self.values, self.saved = values, {}

    def __enter__(self):
        for k, v in self.values.items():
            self.saved[k] = os.environ.get(k)
            os.environ[k] = v

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def time_frames(fn, frames: int, device: str) -> list[float]:
    """GPU time of each of `frames` back-to-back calls (us): CUDA events between consecutive
    calls, one synchronize at the end, so the queue stays full. On the CPU, wall time."""
    if device != "cuda":
        import time
        out = []
        for _ in range(frames):
            t = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t) * 1e6)
        return out
    events = [torch.cuda.Event(enable_timing=True) for _ in range(frames + 1)]
    torch.cuda.synchronize()
    events[0].record()
    for i in range(frames):
        fn()
        events[i + 1].record()
    torch.cuda.synchronize()
    return [events[i].elapsed_time(events[i + 1]) * 1e3 for i in range(frames)]


def run(args) -> dict:
    specs = [s for s in args.envs.split(";")]
    envs = [parse_env(s) for s in specs]
    dev = args.device
    with torch.inference_mode():
        bev = pm.voxelize(list(load_sample()), device=dev)[None]
        engines, firsts = [], []
        for e in envs:
            with env_set(e):
                eng = build_engine(args.model, args.precision, dev == "cuda", dev)
                for _ in range(args.warmup):  # the capture and cuDNN's searches happen here
                    out = eng.run_frame(bev)
                firsts.append([t.float().cpu() for t in out])
            engines.append(eng)
        per_round = [[] for _ in envs]  # [env][round] -> frame times (us)
        for r in range(args.rounds):
            order = range(len(envs)) if r % 2 == 0 else reversed(range(len(envs)))
            for i in order:
                per_round[i].append(time_frames(lambda: engines[i].run_frame(bev), args.frames, dev))
    rows = []
    base_meds = [statistics.median(x) for x in per_round[0]]
    for i, spec in enumerate(specs):
        allv = sorted(v for x in per_round[i] for v in x)
        meds = [statistics.median(x) for x in per_round[i]]
        row = {"env": spec, "median_us": statistics.median(allv),
               "p90_us": allv[min(len(allv) - 1, int(0.9 * len(allv)))], "round_medians_us": meds}
        if i:
            diffs = [m - b for m, b in zip(meds, base_meds)]
            row["paired_diff_us"] = diffs
            row["rounds_faster"] = sum(d < 0 for d in diffs)
            row["max_abs_output_diff"] = max(
                (a - b).abs().max().item() if a.numel() else 0.0
                for a, b in zip(firsts[i], firsts[0]) if a.dtype.is_floating_point)
        rows.append(row)
    return {"model": args.model, "precision": args.precision, "device": dev,
            "gpu": torch.cuda.get_device_name() if dev == "cuda" else "cpu",
            "torch": torch.__version__, "frames": args.frames, "rounds": args.rounds, "rows": rows}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", required=True, help="';'-separated: 'default' or 'NAME=VALUE ...'")
    ap.add_argument("--model", default="priormotion", choices=["priormotion", "motionnet"])
    ap.add_argument("--precision", default="fp16")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.frames < 1 or args.warmup < 1:
        raise SystemExit("--rounds, --frames and --warmup must be >= 1")
    res = run(args)
    print(f"== {res['model']} {res['precision']} on {res['gpu']} (torch {res['torch']}), "
          f"{res['rounds']} rounds x {res['frames']} frames, "
          f"{'GPU time (CUDA events)' if res['device'] == 'cuda' else 'wall time'} a frame (us)")
    for row in res["rows"]:
        line = (f"{row['env']:60s} median {row['median_us']:9.1f} p90 {row['p90_us']:9.1f}  rounds "
                + " ".join(f"{m:.1f}" for m in row["round_medians_us"]))
        if "paired_diff_us" in row:
            line += (f"\n{'':60s} vs the first: " + " ".join(f"{d:+.1f}" for d in row["paired_diff_us"])
                     + f"  (faster in {row['rounds_faster']}/{len(row['paired_diff_us'])}), "
                     f"max |output diff| {row['max_abs_output_diff']:.3g}")
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
