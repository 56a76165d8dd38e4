# SPDX-License-Identifier: Apache-2.0
"""priormotion-rt: info | predict | bench | init-priormotion | train."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch


def cmd_info(args) -> int:
    from priormotion_rt import __version__, build_info
    info = build_info()
    print(f"priormotion-rt {__version__}")
    print(f"  native extension: {'loaded' if info.get('native') else 'NOT loaded: ' + info.get('error', '')}")
    if info.get("native"):
        print(f"  kernels: CPU yes, CUDA {'yes' if info['with_cuda'] else 'no (not built)'}")
        print(f"  built against torch {info['torch_version_built']} with gcc {info['compiler']}, "
              f"OpenMP {'on' if info['openmp'] else 'off'}, ISA {info['cpu_isa_compiled']}")
        print(f"  CPU kernels run: {info.get('cpu_kernels_isa', '?')} paths "
              "(AVX-512, else AVX2, else portable; ATEN_CPU_CAPABILITY narrows them)")
    print(f"  torch {torch.__version__} (CUDA {torch.version.cuda}), CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} threads")
    from priormotion_rt.frozen.conv import supports_packing, widens
    cpu = torch.device("cpu")
    if supports_packing(cpu, torch.float32):
        bf16 = ("widened: oneDNN's float32 primitives, rounded once (no native bf16 on this CPU; "
                "bf16 saves no time here)" if widens(cpu, torch.bfloat16) else "native oneDNN")
        print(f"  CPU bf16: {bf16}")
    print(f"  CUDA devices: {torch.cuda.device_count() if torch.cuda.is_available() else 0}"
          + (f" ({torch.cuda.get_device_name()})" if torch.cuda.is_available() else ""))
    return 0


def _runtime(args):
    from priormotion_rt.models.motionnet import MotionNet
    from priormotion_rt.runtime import Runtime
    if args.checkpoint:
        return Runtime(args.checkpoint, device=args.device, precision=args.precision, threads=args.threads)
    torch.manual_seed(0)
    print("note: no --checkpoint given: MotionNet with freshly initialised weights (seed 0); "
          "timings are real, predictions are not", file=sys.stderr)
    return Runtime(MotionNet(), device=args.device, precision=args.precision, threads=args.threads)


def cmd_predict(args) -> int:
    from priormotion_rt.pointio import read_points
    if len(args.sweeps) != 5:
        print(f"error: --sweeps takes 5 files (oldest first), got {len(args.sweeps)}", file=sys.stderr)
        return 2
    sweeps = [read_points(p, args.point_format) for p in args.sweeps]
    transforms = np.load(args.transforms, allow_pickle=False) if args.transforms else None
    rt = _runtime(args)
    pred = rt.predict(sweeps, transforms=transforms, samples=args.samples, seed=args.seed)
    arrays = {k: v[0] for k, v in pred.numpy().items()}  # one sample: drop the batch axis
    np.savez_compressed(args.out, **arrays)
    kept = int(arrays["keep_mask"].sum())
    print(f"wrote {args.out}: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in arrays.items()))
    print(f"kept cells: {kept} of {arrays['keep_mask'].size}; stages (ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in pred.timings_ms.items()))
    return 0


def cmd_bench(args) -> int:
    from priormotion_rt import kernel_report as KR
    from priormotion_rt.benchmark import environment, frame_benchmark, print_rows, suite
    from priormotion_rt.pointio import load_sample
    if args.suite:
        if args.threads:
            torch.set_num_threads(args.threads)
        if torch.device(args.device).type == "cpu":  # before any row: baselines run under it too
            from priormotion_rt import _native
            _native.host_malloc()
        env = environment()
        print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
        kernels = {k: getattr(args, k) for k in ("dtypes", "ops", "l2", "graphs", "isolate")}
        rows = suite(args.threads or torch.get_num_threads(), args.repeats, args.quick, args.device,
                     args.only.split(",") if args.only else None, kernels)
        kernel_rows = [r for r in rows if "bytes" in r]  # bench_kernels' rows (roofline fields)
        if kernel_rows:
            print(KR.format_tables(kernel_rows))
        timed = KR.measured(rows)  # unavailable implementations: in the tables, not the records
        keys = ("name", "impl", "device", "dtype", "batch", "median_ms", "p90_ms")
        print_rows([{**{k: r.get(k) for k in keys}, "stage": r.get("stage", "-"),
                     "runs": r.get("runs", 0), "dtype": str(r.get("dtype"))} for r in timed])
        if args.json:
            with open(args.json, "w") as f:
                json.dump([{**r, "env": env} for r in timed], f, indent=1, default=str)
            print(f"wrote {len(timed)} records to {args.json}")
        if args.markdown:
            from pathlib import Path
            path = (KR.results_path(env, Path(__file__).resolve().parents[1])
                    if args.markdown == "auto" else args.markdown)
            print(f"wrote {KR.write_markdown(path, rows, env)}")
        return 0
    repeats = args.repeats or (3 if args.quick else 10)
    warmup = 1 if args.quick else 2
    rt = _runtime(args)
    sweeps = load_sample()
    env = environment()
    print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(f"input: bundled nuScenes frame, {sum(len(s) for s in sweeps)} points in 5 sweeps; "
          f"model {rt.kind} ({rt.source}), {rt.precision} on {rt.device}")
    rows = frame_benchmark(rt, sweeps, repeats, warmup)
    for r in rows:
        r["impl"] = f"runtime_{rt.precision}"
    print_rows(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{**r, "env": env} for r in rows], f, indent=1)
        print(f"wrote {len(rows)} records to {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="priormotion-rt", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="build and platform information").set_defaults(func=cmd_info)

    def model_args(sp):
        sp.add_argument("--checkpoint", help="MotionNet or PriorMotion checkpoint (.pth)")
        sp.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
        sp.add_argument("--precision", default="fp32", choices=["fp32", "tf32", "fp16", "bf16"])
        sp.add_argument("--threads", type=int, default=None, help="CPU threads for torch")

    sp = sub.add_parser("predict", help="predict one frame from 5 sweep files")
    model_args(sp)
    sp.add_argument("--sweeps", nargs="+", required=True, help="5 point files, oldest first")
    sp.add_argument("--point-format", default="auto", choices=["auto", "nuscenes", "kitti", "npy"])
    sp.add_argument("--transforms", help=".npy (5, 4, 4) poses of each sweep into the current frame")
    sp.add_argument("--samples", type=int, default=0, help="PriorMotion motion hypotheses K")
    sp.add_argument("--seed", type=int, default=None)
    sp.add_argument("--out", required=True, help="output .npz")
    sp.set_defaults(func=cmd_predict)

    sp = sub.add_parser("bench", help="time the main job on the bundled nuScenes frame")
    model_args(sp)
    sp.add_argument("--repeats", type=int, default=None)
    sp.add_argument("--quick", action="store_true", help="fewer repetitions")
    sp.add_argument("--json", help="write the measured rows as JSON records")
    sp.add_argument("--suite", action="store_true",
                    help="every op and frame benchmark of bench/ against its baselines (source "
                         "checkout; minutes on 2 cores, torch.compile included); on CUDA the ops "
                         "run through bench/bench_kernels.py")
    sp.add_argument("--e2e", action="store_true",
                    help="end-to-end frames, raw points -> outputs, against eager and torch.compile "
                         "(bench/bench_e2e.py, source checkout): the other arguments go to it "
                         "(see bench --e2e --help)")
    sp.add_argument("--only", help="--suite: these bench/ modules, comma list (e.g. bench_kernels)")
    sp.add_argument("--markdown", help="--suite: write the tables here ('auto': "
                                       "bench/results/<gpu>.md) with GPU, driver, torch, CUDA, git")
    sp.add_argument("--dtypes", help="bench_kernels: fp16,bf16,fp32 (default: all on CUDA)")
    sp.add_argument("--ops", help="bench_kernels: cases, comma list (default: all)")
    sp.add_argument("--l2", choices=["warm", "cold", "both"], help="bench_kernels: L2 state "
                                                                    "(default: both on CUDA)")
    sp.add_argument("--graphs", action="store_true", help="bench_kernels: also CUDA-graph replays")
    sp.add_argument("--isolate", action="store_true",
                    help="bench_kernels: one subprocess per case (a crash or hang costs that case)")
    sp.set_defaults(func=cmd_bench)

    for name, (_, _, help_) in FORWARDED.items():
        sub.add_parser(name, help=help_, add_help=False)  # listed in --help; parsed by its owner
    return p


# Subcommands with parsers of their own: everything after the name goes to them untouched.
FORWARDED = {
    "init-priormotion": ("priormotion_rt.models.priormotion", "init_priormotion_main",
                         "write a PriorMotion checkpoint whose stage 1 is a MotionNet checkpoint"),
    "train": ("priormotion_rt.training.train", "main", "train PriorMotion on MotionNet-format samples"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in FORWARDED:
        import importlib
        module, func, _ = FORWARDED[argv[0]]
        return getattr(importlib.import_module(module), func)(argv[1:])
    if argv and argv[0] == "bench" and "--e2e" in argv[1:]:  # its own parser: see bench_e2e.py
        from priormotion_rt.benchmark import e2e_main
        try:
            return e2e_main([a for a in argv[1:] if a != "--e2e"])
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as e:  # bad input (CheckpointError included)
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
