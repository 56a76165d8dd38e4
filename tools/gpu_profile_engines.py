# SPDX-License-Identifier: Apache-2.0
"""Where the GPU time of an engine frame goes: the kernels of one run_frame at 256 x 256, batch 1,
by total GPU time (torch.profiler / CUPTI), with the frame's graph-replay time beside them.

The profiled frame runs without a CUDA graph (cuda_graph=False engines) so that every kernel is a
separate record; kernel durations are the graph's, the gaps between them are not (a graph removes
launch gaps). The sum of kernel times against the graph replay says how far the frame is from
kernel-bound: a replay close to the sum means fewer or faster kernels are the lever, not launches.

    python tools/gpu_profile_engines.py [--precision fp16] [--top 25] [--models priormotion,motionnet]
                                        [--ops 30] [--sequence] [--graph-sequence]

--graph-sequence traces one replay of the graphed frame instead (CUPTI records the kernels inside
a graph one by one): each kernel's stream and start, which shows the branches of the side streams
and which one is the critical path. The profiler stretches the gaps, so the starts are an order,
not a timing.

--ops N adds the N operators (ATen's and ours, as the engine's C++ calls them through the
dispatcher) with the most GPU time of their own kernels, grouped by input shapes: which call an
anonymous row of the kernel table (an elementwise add, a copy) belongs to.
"""
import argparse
import collections
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gpu_check_ops import cuda_time  # noqa: E402

import priormotion_rt as pm  # noqa: E402
from priormotion_rt.models import MotionNet  # noqa: E402
from priormotion_rt.models.priormotion import build_priormotion  # noqa: E402


def engines(name: str, precision: str, graph: bool, device: str = "cuda"):
    """The engine of the benchmarks' random-weight models (manual_seed(0) MotionNet,
    build_priormotion(seed=0)) on `device`."""
    if name == "motionnet":
        torch.manual_seed(0)
        return pm._native._C.MotionNetEngine(dict(MotionNet().eval().state_dict()), precision, device,
                                             None, graph)
    m = build_priormotion(seed=0).eval()
    sd = {k: v.detach().cpu() for k, v in m.state_dict().items()}
    return pm._native._C.PriorMotionEngine(m.config.to_dict(), sd, precision, device, graph)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--precision", default="fp16")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--models", default="priormotion,motionnet")
    ap.add_argument("--ops", type=int, default=0, help="also list the top N operators by shape")
    ap.add_argument("--graph-sequence", action="store_true",
                    help="also trace one graph replay: every kernel with its stream, start and the "
                         "time no stream had a kernel running (the graph's own gaps)")
    ap.add_argument("--sequence", action="store_true",
                    help="also list every GPU activity of the frame in launch order (which layer is which)")
    ap.add_argument("--report", default="",
                    help="also print the graphed engine's report lines containing this text "
                         "(e.g. conv3x3: which convolutions PRIORMOTION_CONV3X3=auto timed and took)")
    a = ap.parse_args()
    bev = (torch.rand(1, 5, 256, 256, 13, generator=torch.Generator().manual_seed(0)) < 0.01).cuda()
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}, {a.precision}, batch 1, 256 x 256")
    with torch.inference_mode():
        for name in a.models.split(","):
            graphed, eager = engines(name, a.precision, True), engines(name, a.precision, False)
            med, p90 = cuda_time(lambda: graphed.run_frame(bev, False), repeats=100, warmup=5)
            for _ in range(3):
                eager.run_frame(bev)
            torch.cuda.synchronize()
            with profile(activities=[ProfilerActivity.CUDA]) as prof:
                eager.run_frame(bev)
                torch.cuda.synchronize()
            by = collections.defaultdict(lambda: [0, 0.0])
            n, total = 0, 0.0
            seq = []
            for e in prof.events():
                if e.device_type == torch.autograd.DeviceType.CUDA:
                    seq.append((e.time_range.start, e.time_range.elapsed_us(), e.name))
                    d = e.time_range.elapsed_us() / 1e3  # the kernel's (memset's, copy's) duration
                    by[e.name][0] += 1
                    by[e.name][1] += d
                    n, total = n + 1, total + d
            print(f"\n== {name}: graph replay median {med / 1e3:.3f} ms (p90 {p90 / 1e3:.3f}); "
                  f"{n} GPU activities (kernels, memsets, copies) summing to {total:.3f} ms")
            if a.report:
                for line in graphed.report():
                    if a.report in line:
                        print(f"report: {line}")
            print(f"{'ms':>8} {'%':>5} {'count':>5}  kernel")
            for k, (c, d) in sorted(by.items(), key=lambda kv: -kv[1][1])[:a.top]:
                print(f"{d:8.3f} {100 * d / max(total, 1e-9):5.1f} {c:5d}  {k[:110]}")
            if a.sequence:
                print(f"{'start us':>9} {'us':>7}  kernel (launch order)")
                t0 = min((s for s, _, _ in seq), default=0)
                for s0, d, k in sorted(seq):
                    print(f"{s0 - t0:9.1f} {d:7.1f}  {k[:120]}")
            if a.ops:
                print_ops(eager, bev, a.ops)
            if a.graph_sequence:
                print_graph_sequence(graphed, bev)


def print_graph_sequence(graphed, bev) -> None:
    """One graph replay under CUPTI, which records the kernels inside a graph one by one: start,
    duration and stream of each, and where the GPU had no kernel running. The replay's span minus
    its busy time is what the dependencies and the graph's launch latency cost; the per-stream
    busy times say which branch is the long one."""
    import json
    import tempfile
    for _ in range(3):
        graphed.run_frame(bev, False)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        graphed.run_frame(bev, False)
        torch.cuda.synchronize()
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        prof.export_chrome_trace(f.name)
        trace = json.load(open(f.name))
    ev = sorted((e["ts"], e.get("dur", 0.0), e.get("args", {}).get("stream", -1), e["name"])
                for e in trace.get("traceEvents", [])
                if e.get("ph") == "X" and e.get("cat") in ("kernel", "gpu_memset", "gpu_memcpy"))
    if not ev:
        print("\ngraph sequence: CUPTI recorded no kernels inside the replay")
        return
    t0, t1 = ev[0][0], max(s + d for s, d, _, _ in ev)
    busy, end = 0.0, t0
    for s0, d, _, _ in ev:  # the union of the kernels' intervals
        busy += max(0.0, s0 + d - max(s0, end))
        end = max(end, s0 + d)
    per = collections.defaultdict(lambda: [0, 0.0])
    for _, d, st, _ in ev:
        per[st][0] += 1
        per[st][1] += d
    print(f"\n== graph replay: {len(ev)} activities over {t1 - t0:.1f} us, some kernel running "
          f"{busy:.1f} us, none {t1 - t0 - busy:.1f} us")
    print("  per stream: " + ", ".join(f"stream {k}: {c} kernels {d:.1f} us" for k, (c, d) in sorted(per.items())))
    print(f"{'start us':>9} {'us':>7} {'idle':>6} {'stream':>6}  kernel (replay order)")
    end = t0
    for s0, d, st, k in ev:
        idle = max(0.0, s0 - end)
        end = max(end, s0 + d)
        print(f"{s0 - t0:9.1f} {d:7.1f} {idle:6.1f} {st:6}  {k[:110]}")


def print_ops(eager, bev, top: int) -> None:
    """Operators by the GPU time of their own kernels, per input shapes."""
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA], record_shapes=True) as prof:
        eager.run_frame(bev)
        torch.cuda.synchronize()
    rows = [e for e in prof.key_averages(group_by_input_shape=True) if e.self_device_time_total > 0]
    rows.sort(key=lambda e: -e.self_device_time_total)
    print(f"{'ms':>8} {'count':>5}  operator  input shapes")
    for e in rows[:top]:
        shapes = str(e.input_shapes)
        print(f"{e.self_device_time_total / 1e3:8.3f} {e.count:5d}  {e.key}  {shapes[:150]}")


if __name__ == "__main__":
    main()
