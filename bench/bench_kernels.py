# SPDX-License-Identifier: Apache-2.0
"""Every priormotion op at its realistic shapes against its PyTorch baselines, on CUDA or CPU.

    python bench/bench_kernels.py --device cuda [--dtypes fp16,bf16,fp32] [--ops voxel,ssa,...]
        [--l2 warm|cold|both] [--graphs] [--isolate] [--json rows.json] [--markdown auto|FILE]
    python bench/bench_kernels.py --from-json a.json b.json --markdown auto   (tables only)

Cases (bench/kernel_cases.py; the shapes of bench_voxel_scatter / _window_attention / _sgru_step):
  voxel_scatter       5 nuScenes sweeps (~140k points) -> (5, 13, 256, 256) "frames" grid of the
                      dtype (fp16 = the model input), zero-fill included
  voxel_cells         the same sweeps -> one int32 / int64 offset a point into that grid (its
                      dtype is the index dtype: --dtypes int32,int64; both where none is asked)
  tsa, ssa_shift0/4,  window attention, 4 heads of 16; SDPA rows include the split/partition/roll/
  pca                 merge (the SSA float mask, bias + shift, is built once outside the timing)
  sgru_step           one SGRU step, B=1, hid 64, 64 x 64 (eager: the faster memory format)
  sgru_rollout        20 steps + the Z0 halves (dspg.SGRU.forward)
  upsample_concat     STPN 8_1: nearest x2 of (1, 64, 128, 128) | max of (5, 32, 256, 256)
  motion_postprocess  (1, 20, 2, 256, 256) increments, 5 classes, 2 states
  occupancy_conv      MotionNet's conv_pre_1 on the bundled frame's (1, 5, 256, 256, 13) grid
                      (eager: cast + channels-last conv2d + ReLU, what the model runs)
  motion_heads        MotionNet's heads + post-processing at 256 x 256 (eager: both conv2d, the
                      casts, the reference post-processing; "unfused": with the native one)
  occupancy_stem      conv_pre_1 + conv_pre_2 fused (eager: both conv2d; "unfused": occupancy_conv
                      + the library conv)
  fsd_decode          PriorMotion's 20 FSD steps over one base, (1, 20, 512, 65, 65) corners ->
                      (1, 20, 2, 256, 256) ("per_step": 20 one-step calls + a stack)
  fsd_tapsum_decode   PriorMotion's FSD after the rollout by tap sums: the 1x1 of the 20 hidden
                      maps to (20, 288, 64, 64) + the op ("corners": the corner conv + fsd_decode)
  attention_mlp_tsa,  the tail of a TSA / Swin block (proj, residual, LayerNorm, fc1, GELU, fc2,
  attention_mlp_swin  residual; record name attention_mlp): 81920 x 64 rows, hidden 128 / 4096 x
                      64, hidden 256
  stable_topk_b1,     PriorMotion's instance selection (record name stable_topk; fp32 only): the
  stable_topk_b8      64 largest of 4096 peak keys a row, ties by the lower index, B = 1 / 8
                      (eager: the engine's stable sort of -x, slice and gather on the device)
Implementations: ours (the native op; "unavailable" where this build has no kernel for the
device), torch_eager (the plain PyTorch reference), torch_compile (of the reference: max-autotune
on CUDA, Inductor freezing on CPU; compile time excluded, in the note), sdpa_<backend> (attention,
each of FLASH, EFFICIENT, CUDNN, MATH forced with torch.nn.attention.sdpa_kernel). Anything that
raises (no kernel, backend refuses the inputs, compile error) becomes an "unavailable" row with the
reason; every result is checked against the reference (a MISMATCH note, not an abort).
Timing: priormotion_rt.gpu_timing (CUDA events, >= 100 runs on CUDA, warm and cold L2); counts,
floors, goals and tables: priormotion_rt.kernel_report.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "bench")]
from kernel_cases import (CASES, DEFAULT_DTYPES, DTYPES, INDEX_DTYPES, NAMES,  # noqa: E402,F401
                          Case, Unavailable, _raise, build, case_dtypes, impl_names)

from priormotion_rt import kernel_report as KR  # noqa: E402
from priormotion_rt.benchmark import environment, summarize  # noqa: E402
from priormotion_rt.gpu_timing import Flusher, capture_graph, measure  # noqa: E402

MIN_CUDA_RUNS = 100


# ------------------------------------------------------------------------------------------------
# Running one case

def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _reason(e: BaseException, caught=()) -> str:
    msg = (str(e).strip().splitlines() or [""])[0][:200]
    why = [str(w.message).strip().splitlines()[0][:160] for w in caught
           if issubclass(w.category, UserWarning)][:2]
    head = msg if isinstance(e, Unavailable) else f"{type(e).__name__}: {msg}"
    return head + (f" [{'; '.join(why)}]" if why else "")


def _max_diff(got, want) -> float:
    if isinstance(got, (tuple, list)):
        return max(_max_diff(a, b) for a, b in zip(got, want))
    if got.shape != want.shape:
        return math.inf
    return float((got.double() - want.double()).abs().max()) if got.numel() else 0.0


def _compile_factory(case: Case, dev: torch.device, mode: str, notes: dict):
    def make():
        target, args = case.ref
        torch._dynamo.reset()  # each case compiles fresh: no recompile limits across dtypes
        compiled = torch.compile(target, dynamic=False,
                                 **({} if mode == "default" else {"mode": mode}))
        if dev.type == "cpu":  # as the CPU benches: weights become prepacked constants
            import torch._inductor.config as inductor_config
            # compile in-process: a worker pool still starting up would steal the 2 cores from
            # the timings that follow
            ctx = inductor_config.patch(freezing=True, compile_threads=1)
        else:
            ctx = contextlib.nullcontext()
        t0 = time.perf_counter()
        with ctx:
            compiled(*args)  # compiles (and autotunes) here, outside any timing
        _sync(dev)
        notes["compile_s"] = time.perf_counter() - t0
        return lambda: compiled(*args)
    return make


def factories(case: Case, dev: torch.device, compile_mode: str | None, notes: dict) -> dict:
    """impl -> zero-argument factory of the callable to time, in table order. A factory raises
    where the implementation does not exist (Unavailable, or the library's own error)."""
    fn_ref, args = case.ref
    out = {"ours": case.impls["ours"], "torch_eager": lambda: (lambda: fn_ref(*args))}
    if compile_mode:
        out["torch_compile"] = _compile_factory(case, dev, compile_mode, notes)
    else:
        out["torch_compile"] = lambda: _raise(Unavailable("skipped (--quick or --compile-mode "
                                                          "none)"))
    out.update({k: v for k, v in case.impls.items() if k != "ours"})
    return out


def run_case(case: Case, dev: torch.device, dtype: str, repeats: int, warmup: int,
             l2s: tuple[str, ...], graphs: bool, compile_mode: str | None, rounds: int,
             peaks: dict | None, flusher: Flusher | None) -> list[dict]:
    fn_ref, args = case.ref
    with torch.inference_mode():
        try:
            want = fn_ref(*args)
        except Exception as e:  # the reference itself cannot run here: nothing to check against
            want, ref_error = None, _reason(e)
        compile_notes: dict = {}
        makers = factories(case, dev, compile_mode, compile_notes)
        fns, bad, extra = {}, {}, {}
        for impl, make in makers.items():
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    fn = make()
                    got = fn()
                    _sync(dev)
                except Exception as e:
                    bad[impl] = _reason(e, caught)
                    if dev.type == "cuda":
                        torch.cuda.empty_cache()
                    continue
            fns[impl] = fn
            ex = dict(case.notes.get(impl, {}))
            if impl == "torch_compile":
                ex["compile_s"] = compile_notes.get("compile_s")
            if want is None:
                ex["check"] = f"unchecked (reference failed: {ref_error})"
            else:
                d = _max_diff(got, want)
                ex["max_abs_diff"] = d
                if d > case.tol:
                    ex["check"] = f"MISMATCH max|diff| {d:.3g} > {case.tol:g}"
            extra[impl] = ex
            del got
        rows = []
        common = {"config": case.config}
        for l2 in l2s:
            samples = {k: [] for k in fns}
            per = max(1, -(-repeats // rounds))
            for r in range(rounds):  # interleaved rounds: load from others hits all alike
                for impl, fn in fns.items():
                    if impl in bad:
                        continue
                    try:
                        samples[impl] += measure(fn, dev, per, warmup if r == 0 else 2, l2,
                                                 flusher)
                    except Exception as e:
                        bad[impl] = f"failed while timing ({l2} L2): {_reason(e)}"
            for impl, s in samples.items():
                if s and impl not in bad:
                    rows.append(KR.record(case.name, impl, dev.type, dtype, summarize(s),
                                          case.nbytes, case.flops, peaks, l2=l2, **common,
                                          **extra[impl]))
        if graphs:  # last: a failed capture must not disturb the plain timings
            rows += _graph_rows(case, fns, bad, dev, dtype, repeats, warmup, l2s, peaks,
                                flusher, common)
        for impl, why in bad.items():
            rows.append(KR.record(case.name, impl, dev.type, dtype, None, case.nbytes,
                                  case.flops, peaks, reason=why, **common))
    order = list(makers)
    rows.sort(key=lambda r: (r.get("l2") is None, l2s.index(r["l2"]) if r.get("l2") else 0,
                             bool(r.get("cuda_graph")), order.index(r["impl"])))
    KR.add_ratios(rows)
    return rows


def _graph_rows(case, fns, bad, dev, dtype, repeats, warmup, l2s, peaks, flusher, common):
    """The same calls replayed from a captured CUDA graph (no launch gaps). torch_compile is left
    out: max-autotune already replays CUDA graphs."""
    rows = []
    for impl, fn in fns.items():
        if impl in bad or impl == "torch_compile":
            continue
        try:
            replay = capture_graph(fn, dev)
        except Exception as e:  # host syncs (boolean masks), CPU tensors, ...
            rows.append(KR.record(case.name, impl, dev.type, dtype, None, case.nbytes,
                                  case.flops, peaks, reason=f"graph capture: {_reason(e)}",
                                  cuda_graph=True, **common))
            with contextlib.suppress(Exception):
                torch.cuda.synchronize(dev)
            continue
        for l2 in l2s:
            try:
                stats = summarize(measure(replay, dev, repeats, warmup, l2, flusher))
            except Exception as e:
                rows.append(KR.record(case.name, impl, dev.type, dtype, None, case.nbytes,
                                      case.flops, peaks, reason=f"graph replay: {_reason(e)}",
                                      l2=l2, cuda_graph=True, **common))
                break
            rows.append(KR.record(case.name, impl, dev.type, dtype, stats, case.nbytes,
                                  case.flops, peaks, l2=l2, cuda_graph=True, **common))
    return rows


# ------------------------------------------------------------------------------------------------

def select(ops) -> list[str]:
    """Case keys from names: a key, a key prefix ("ssa", "sgru") or a record-name prefix
    ("window_attention"); None or "all": every case."""
    if not ops or ops == "all":
        return list(CASES)
    items = ops.split(",") if isinstance(ops, str) else list(ops)
    keys = []
    for item in items:
        item = item.strip()
        hit = [k for k in CASES if k.startswith(item) or NAMES[k].startswith(item)]
        if not hit:
            raise ValueError(f"unknown op {item!r}; cases: {', '.join(CASES)}")
        keys += [k for k in hit if k not in keys]
    return keys


def settings(device: str, repeats: int | None, quick: bool, l2: str | None,
             compile_mode: str | None) -> dict:
    """Repeats, warm-up, rounds, L2 variants and compile mode for a device."""
    cuda = torch.device(device).type == "cuda"
    repeats = repeats or (50 if quick else 100)
    if cuda:
        repeats = max(repeats, MIN_CUDA_RUNS)  # issue 5: >= 100 timed runs; cheap on the GPU
    l2 = l2 or ("both" if cuda else "warm")
    l2s = ("warm", "cold") if l2 == "both" else (l2,)
    if compile_mode in (None, "auto"):
        compile_mode = None if quick else ("max-autotune" if cuda else "default")
    elif compile_mode == "none":
        compile_mode = None
    return {"repeats": repeats, "warmup": 25 if cuda else (3 if quick else 10),
            "rounds": 1 if cuda else 5, "l2s": l2s, "compile_mode": compile_mode}


def run(threads: int = 2, repeats: int | None = None, quick: bool = False, device: str = "cpu",
        dtypes=None, ops=None, l2: str | None = None, graphs: bool = False,
        compile_mode: str | None = "auto", isolate: bool = False, case_timeout: float = 600,
        on_rows=None) -> list[dict]:
    """Benchmark rows of every selected case and dtype (unavailable implementations included,
    with median_ms None and a reason). on_rows(rows) is called after each case (partial results
    survive a time limit)."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but torch.cuda.is_available() is False")
    dtypes = [d.strip() for d in dtypes.split(",")] if isinstance(dtypes, str) else \
        list(dtypes or DEFAULT_DTYPES[dev.type])
    for d in dtypes:
        if d not in DTYPES and d not in INDEX_DTYPES:
            raise ValueError(f"dtype must be one of {(*DTYPES, *INDEX_DTYPES)}, got {d!r}")
    keys = select(ops)
    st = settings(device, repeats, quick, l2, compile_mode)
    if graphs and dev.type != "cuda":
        print("[bench_kernels] --graphs: CUDA graphs need a CUDA device; ignored", flush=True)
        graphs = False
    if isolate:
        return _run_isolated(keys, dtypes, threads, quick, device, st, graphs, case_timeout,
                             on_rows)
    before, bench_before = torch.get_num_threads(), torch.backends.cudnn.benchmark
    torch.set_num_threads(threads)
    torch.backends.cudnn.benchmark = True  # eager convolutions get their best cuDNN algorithm
    peaks = KR.peaks_for(torch.cuda.get_device_name(dev) if dev.type == "cuda" else None)
    flusher = Flusher(dev) if "cold" in st["l2s"] else None
    rows: list[dict] = []
    try:
        for key in keys:
            for dtype in case_dtypes(key, dtypes):
                t0 = time.perf_counter()
                try:
                    case = build(key, dtype, dev)
                except Exception as e:
                    rows.append(KR.record(NAMES[key], "all", dev.type, dtype, None, 0, 0, peaks,
                                          reason=f"case setup: {_reason(e)}", config=key))
                    continue
                rows += run_case(case, dev, dtype, st["repeats"], st["warmup"], st["l2s"],
                                 graphs, st["compile_mode"], st["rounds"], peaks, flusher)
                print(f"[bench_kernels] {key} {dtype}: {time.perf_counter() - t0:.1f} s",
                      flush=True)
                del case
                if dev.type == "cuda":
                    torch.cuda.empty_cache()
                if on_rows:
                    on_rows(rows)
    finally:
        torch.set_num_threads(before)
        torch.backends.cudnn.benchmark = bench_before
    return rows


def _run_isolated(keys, dtypes, threads, quick, device, st, graphs, case_timeout, on_rows):
    """One subprocess per case, killed (with its compile workers) after case_timeout seconds: a
    hang, a crash or a sticky CUDA error costs that case only. SIGTERM (an outer `timeout`) kills
    the running case too and keeps what it had measured."""
    rows: list[dict] = []
    l2 = "both" if len(st["l2s"]) == 2 else st["l2s"][0]

    def on_term(signum, frame):
        raise SystemExit(128 + signum)  # unwinds through the finally below

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        for key in keys:
            with tempfile.TemporaryDirectory() as d:
                out = Path(d) / "rows.json"
                cmd = [sys.executable, str(Path(__file__).resolve()), "--device", device,
                       "--ops", key, "--dtypes", ",".join(dtypes), "--threads", str(threads),
                       "--repeats", str(st["repeats"]), "--l2", l2, "--compile-mode",
                       st["compile_mode"] or "none", "--json", str(out), "--no-table"]
                cmd += ["--quick"] * quick + ["--graphs"] * graphs
                proc = subprocess.Popen(cmd, start_new_session=True)
                why = "was interrupted"
                try:
                    rc = proc.wait(timeout=case_timeout)
                    why = f"exited with {rc}" if rc else None
                except subprocess.TimeoutExpired:
                    why = f"timed out after {case_timeout:.0f} s"
                finally:
                    if proc.poll() is None:
                        os.killpg(proc.pid, signal.SIGKILL)
                        proc.wait()
                    got = json.loads(out.read_text())["rows"] if out.exists() else []
                    rows += got
                    if why:
                        done = {r["dtype"] for r in got}
                        rows += [KR.record(NAMES[key], "all", torch.device(device).type, dt,
                                           None, 0, 0, None, reason=f"isolated run {why}",
                                           config=key)
                                 for dt in case_dtypes(key, dtypes) if dt not in done]
                    if on_rows:
                        on_rows(rows)
    finally:
        signal.signal(signal.SIGTERM, old)
    return rows


def write_json(path: str | Path, rows: list[dict], env: dict) -> None:
    """This script's own file: every row (unavailable ones included) and the environment."""
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps({"environment": env, "rows": rows}, indent=1, default=str))
    tmp.replace(path)


def read_json(path: str | Path) -> tuple[list[dict], dict]:
    d = json.loads(Path(path).read_text())
    if isinstance(d, list):  # `priormotion-rt bench --json` records (env in each)
        return d, (d[0].get("env", {}) if d else {})
    return d["rows"], d.get("environment", {})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtypes", help="comma list of fp16,bf16,fp32 (default: all three on CUDA, "
                                     "fp32,bf16 on CPU) and int32,int64 (voxel_cells' index "
                                     "dtype; default: both)")
    ap.add_argument("--ops", help=f"comma list (prefixes work) of {', '.join(CASES)}")
    ap.add_argument("--repeats", type=int, help="timed runs per row (default 100; >= 100 on CUDA)")
    ap.add_argument("--quick", action="store_true", help="50 runs (CPU) and no torch.compile")
    ap.add_argument("--threads", type=int, default=2, help="CPU intra-op threads")
    ap.add_argument("--l2", choices=["warm", "cold", "both"],
                    help="L2 state (default: both on CUDA, warm on CPU)")
    ap.add_argument("--graphs", action="store_true", help="also time CUDA-graph replays")
    ap.add_argument("--compile-mode", default="auto",
                    help="auto (max-autotune on CUDA, freezing on CPU), default, "
                         "max-autotune-no-cudagraphs, ..., or none")
    ap.add_argument("--isolate", action="store_true", help="one subprocess per case")
    ap.add_argument("--case-timeout", type=float, default=600, help="seconds, with --isolate")
    ap.add_argument("--json", help="write all rows (and the environment) here, after every case")
    ap.add_argument("--markdown", help="write the tables as markdown: a path, or 'auto' for "
                                       "bench/results/<gpu>.md")
    ap.add_argument("--from-json", nargs="+", help="no timing: render these --json files")
    ap.add_argument("--no-table", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.from_json:
        rows, env = [], {}
        for f in a.from_json:
            r, e = read_json(f)
            rows, env = rows + r, env or e
    else:
        env = environment()
        print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()), flush=True)
        rows = run(a.threads, a.repeats, a.quick, a.device, a.dtypes, a.ops, a.l2, a.graphs,
                   a.compile_mode, a.isolate, a.case_timeout,
                   on_rows=(lambda rs: write_json(a.json, rs, env)) if a.json else None)
        if a.json:
            write_json(a.json, rows, env)
    if not a.no_table:
        print(KR.format_tables(rows))
    if a.markdown:
        path = KR.results_path(env, REPO) if a.markdown == "auto" else Path(a.markdown)
        print(f"wrote {KR.write_markdown(path, rows, env)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
