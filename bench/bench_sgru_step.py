# SPDX-License-Identifier: Apache-2.0
"""sgru_step (one SGRU step) and sgru_rollout (20 steps) at the design shapes against two baselines.

    python bench/bench_sgru_step.py [--threads 2] [--repeats 100] [--quick] [--json out.json]

Design shapes: B=1, hid=64, latent=32, 64 x 64 grid (DSpG at 1/4 resolution), float32 and bfloat16.
Rows per dtype:
  sgru_step    ours           the native op (weights packed once and cached: the steady state)
               torch_eager    the best plain PyTorch step (SGRU.forward's loop body), the faster of
                              contiguous and channels-last activations (which one is printed)
               torch_compile  torch.compile of that step as a module with
                              torch._inductor.config.freezing = True (weights become prepacked
                              constants); compile time excluded, printed
  sgru_rollout the same three for dspg.SGRU.forward, 20 steps including the Z0 halves
Median and p90 (and min, the estimate least moved by other processes on a shared machine) over
>= 50 timed runs after warm-up (the rollout: 50); the runs of the implementations of one row are
interleaved in 10 rounds so that load from other processes falls on all of them alike.
"floor": the two oneDNN convolutions of a step alone (prepacked, z terms fused), timed in the same
rounds (x20 for the rollout): what any implementation that keeps the convolutions in the library
pays at least.
FLOPs count the convolutions only (2 * MACs); the pointwise math is < 0.1 % of them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from priormotion_rt.benchmark import environment, summarize, time_fn  # noqa: E402
from priormotion_rt.models.dspg import SGRU  # noqa: E402
from priormotion_rt.ops.sgru_step import sgru_forward, sgru_step, sgru_z_terms  # noqa: E402

CPU = torch.device("cpu")
B, HID, LATENT, H, W, STEPS = 1, 64, 32, 64, 64, 20
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class EagerStep(nn.Module):
    """The loop body of SGRU.forward: (h, gate_z, cand_z) -> h_next."""

    def __init__(self, wg: torch.Tensor, wc: torch.Tensor):
        super().__init__()
        self.wg = nn.Parameter(wg, requires_grad=False)
        self.wc = nn.Parameter(wc, requires_grad=False)

    def forward(self, h, gz, cz):
        u, r = torch.sigmoid(gz + F.conv2d(h, self.wg, padding=1)).chunk(2, dim=1)
        c = torch.tanh(cz + F.conv2d(r * h, self.wc, padding=1))
        return (1 - u) * h + u * c


def step_flops() -> int:
    return 2 * B * H * W * 9 * HID * (2 * HID + HID)


def rollout_flops() -> int:
    return STEPS * step_flops() + 2 * B * H * W * 9 * LATENT * (2 * HID + HID)


def conv_floor_fn(h, gz, cz, wg, wc):
    """The two oneDNN convolutions of a step alone (prepacked weights, z terms added in the conv):
    the floor of any implementation that keeps the convolutions in the library. Where oneDNN has
    no bf16 kernels on this CPU (AVX2 only), the float32 ones: the op widens bf16 to them there."""
    mk, one = torch.ops.mkldnn, [1, 1]
    if h.dtype == torch.bfloat16 and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        h, gz, cz, wg, wc = (t.float() for t in (h, gz, cz, wg, wc))
    size = list(h.shape)
    wgp = mk._reorder_convolution_weight(wg, one, one, one, 1, size)
    wcp = mk._reorder_convolution_weight(wc, one, one, one, 1, size)

    def f():
        mk._convolution_pointwise.binary(h, gz, wgp, None, one, one, one, 1, "add", None, None, [],
                                         None)
        mk._convolution_pointwise.binary(h, cz, wcp, None, one, one, one, 1, "add", None, None, [],
                                         None)
    return f


def compile_frozen(module: nn.Module, *args) -> tuple[object, float]:
    import torch._inductor.config as inductor_config
    inductor_config.freezing = True
    torch._dynamo.reset()
    fn = torch.compile(module)
    t0 = time.perf_counter()
    fn(*args)
    return fn, time.perf_counter() - t0


def interleaved(fns: dict, repeats: int, warmup: int, rounds: int = 10) -> dict:
    samples = {k: [] for k in fns}
    per = max(1, -(-repeats // rounds))
    for k, f in fns.items():
        time_fn(f, 0, warmup, CPU)
    for _ in range(rounds):
        for k, f in fns.items():
            samples[k] += time_fn(f, per, 1, CPU)
    return {k: summarize(v) for k, v in samples.items()}


def run(threads: int = 2, repeats: int = 100, quick: bool = False,
        dtypes: tuple = tuple(DTYPES)) -> list[dict]:
    """Time every implementation in this process; returns benchmark rows (and prints nothing)."""
    torch.set_num_threads(threads)
    repeats = max(50, min(repeats, 50) if quick else repeats)
    warmup = 5 if quick else 20
    cl = torch.channels_last
    rows = []
    for dname in dtypes:
        dtype = DTYPES[dname]
        torch.manual_seed(0)
        sgru = SGRU(LATENT, HID, STEPS).eval().to(dtype)
        z = torch.randn(B, LATENT, H, W).to(dtype)
        h0 = (0.5 * torch.randn(B, HID, H, W)).to(dtype)
        with torch.no_grad():
            gz, cz = sgru_z_terms(z, sgru.gates.weight, sgru.gates.bias, sgru.candidate.weight,
                                  sgru.candidate.bias)
            wg = sgru.gates.weight[:, LATENT:].contiguous()
            wc = sgru.candidate.weight[:, LATENT:].contiguous()
            eager = EagerStep(wg, wc).eval()
            acts = {"contiguous": (h0, gz, cz),
                    "channels_last": tuple(t.contiguous(memory_format=cl) for t in (h0, gz, cz))}
            # The faster layout for eager (the same one is handed to compile).
            lay = interleaved({k: (lambda a=a: eager(*a)) for k, a in acts.items()},
                              max(20, repeats // 4), warmup)
            best = min(lay, key=lambda k: lay[k]["median_ms"])
            args = acts[best]
            compiled, ctime = compile_frozen(eager, *args)
            ours_args = acts["channels_last"]
            ref = eager(*args)
            err = {"ours": (sgru_step(*ours_args, wg, wc, backend="native") - ref).abs().max(),
                   "torch_compile": (compiled(*args) - ref).abs().max()}
            res = interleaved({
                "ours": lambda: sgru_step(*ours_args, wg, wc, backend="native"),
                "torch_eager": lambda: eager(*args),
                "torch_compile": lambda: compiled(*args),
                "floor": conv_floor_fn(*ours_args, wg, wc)}, repeats, warmup)
            floor = res.pop("floor")["median_ms"]
            for impl, s in res.items():
                rows.append({"name": "sgru_step", "impl": impl, "device": "cpu", "dtype": dname,
                             "batch": B, **s, "threads": threads, "flops": step_flops(),
                             "gflop_s": step_flops() / (s["median_ms"] * 1e-3) / 1e9,
                             "layout": "channels_last" if impl == "ours" else best,
                             "compile_s": ctime if impl == "torch_compile" else None,
                             "conv_floor_ms": floor,
                             "max_abs_diff_vs_eager": float(err.get(impl, 0.0)),
                             "eager_layouts_ms": {k: v["median_ms"] for k, v in lay.items()}})

            # Rollout: 20 steps + the Z0 halves, as dspg.SGRU.forward.
            racts = {"contiguous": (z, h0),
                     "channels_last": (z.contiguous(memory_format=cl),
                                       h0.contiguous(memory_format=cl))}
            rlay = interleaved({k: (lambda a=a: sgru(*a)) for k, a in racts.items()},
                               max(10, repeats // 10), 2)
            rbest = min(rlay, key=lambda k: rlay[k]["median_ms"])
            rargs = racts[rbest]
            rcompiled, rctime = compile_frozen(sgru, *rargs)
            rref = sgru(*rargs)
            rerr = {"ours": (sgru_forward(sgru, *racts["channels_last"], backend="native")
                             - rref).abs().max()}
            rerr["torch_compile"] = (rcompiled(*rargs) - rref).abs().max()
            fns = {"ours": lambda: sgru_forward(sgru, *racts["channels_last"], backend="native"),
                   "torch_eager": lambda: sgru(*rargs),
                   "torch_compile": lambda: rcompiled(*rargs)}
            rres = interleaved(fns, 50, 3)
            for impl, s in rres.items():
                rows.append({"name": "sgru_rollout", "impl": impl, "device": "cpu", "dtype": dname,
                             "batch": B, **s, "threads": threads, "steps": STEPS,
                             "flops": rollout_flops(),
                             "gflop_s": rollout_flops() / (s["median_ms"] * 1e-3) / 1e9,
                             "layout": "channels_last" if impl == "ours" else rbest,
                             "compile_s": rctime if impl == "torch_compile" else None,
                             "conv_floor_ms": STEPS * floor,
                             "max_abs_diff_vs_eager": float(rerr.get(impl, 0.0)),
                             "eager_layouts_ms": {k: v["median_ms"] for k, v in rlay.items()}})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=100, help="timed runs per row (>= 50)")
    ap.add_argument("--quick", action="store_true", help="50 runs, short warm-up")
    ap.add_argument("--json", help="also write the rows (with the environment) here")
    ap.add_argument("--dtypes", default=",".join(DTYPES),
                    help="comma-separated subset of " + ", ".join(DTYPES) + " (bf16's baselines "
                    "take minutes on CPUs without native bf16 convolutions)")
    args = ap.parse_args()
    dtypes = tuple(args.dtypes.split(","))
    if not set(dtypes) <= set(DTYPES):
        ap.error(f"--dtypes: {args.dtypes!r}: each must be one of {', '.join(DTYPES)}")
    load0 = os.getloadavg()[0]
    rows = run(args.threads, args.repeats, args.quick, dtypes)
    env = environment()
    env["loadavg_1min_before_after"] = f"{load0:.2f}/{os.getloadavg()[0]:.2f}"
    print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items())
          + f", cpu_capability={torch.backends.cpu.get_cpu_capability()}")
    print(f"shapes: B={B}, hid={HID}, latent={LATENT}, {H}x{W}; "
          f"step {step_flops() / 1e6:.0f} MFLOP, "
          f"rollout ({STEPS} steps + Z0 halves) {rollout_flops() / 1e9:.2f} GFLOP; "
          f"{args.threads} threads")
    print(f"{'name':12s} {'dtype':5s} {'impl':13s} {'layout':13s} {'median ms':>9s} {'p90 ms':>8s} "
          f"{'min ms':>8s} "
          f"{'runs':>4s} {'GFLOP/s':>8s} {'vs eager':>8s} {'vs compile':>10s} {'floor ms':>8s} "
          f"{'compile s':>9s} {'max|diff|':>9s}")
    for r in rows:
        same = {x["impl"]: x["median_ms"] for x in rows
                if x["name"] == r["name"] and x["dtype"] == r["dtype"]}
        ve = same["torch_eager"] / r["median_ms"]
        vc = f"{same['torch_compile'] / r['median_ms']:9.2f}x" if "torch_compile" in same else \
            f"{'-':>10s}"
        cs = f"{r['compile_s']:9.1f}" if r["compile_s"] is not None else f"{'-':>9s}"
        print(f"{r['name']:12s} {r['dtype']:5s} {r['impl']:13s} {r['layout']:13s} "
              f"{r['median_ms']:9.3f} {r['p90_ms']:8.3f} {r['min_ms']:8.3f} {r['runs']:4d} "
              f"{r['gflop_s']:8.1f} "
              f"{ve:7.2f}x {vc} {r['conv_floor_ms']:8.3f} {cs} {r['max_abs_diff_vs_eager']:9.2e}")
    lays = {(r["name"], r["dtype"]): r["eager_layouts_ms"] for r in rows}
    print("eager medians by layout (ms): " + "; ".join(
        f"{n} {d}: " + ", ".join(f"{k} {v:.3f}" for k, v in lay.items())
        for (n, d), lay in lays.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{**r, "env": env} for r in rows], f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
