# SPDX-License-Identifier: Apache-2.0
"""GPU proof for the ops that have CUDA kernels: CUDA == CPU (bit-exact where promised), opcheck on
CUDA inputs, torch.compile(fullgraph=True), CUDA-graph capture and replay, and CUDA-event timings
against the plain PyTorch formulation. Run on the GPU machine after a CUDA build:

    PRIORMOTION_SHARED=.fixtures python tools/gpu_check_ops.py [--sanitize]

--sanitize: only the small correctness calls (for compute-sanitizer), no timing loops.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

import priormotion_rt as pm
from priormotion_rt import pointio
from priormotion_rt.ops import motion_postprocess_reference, voxel_scatter_reference

OK = []


def check(name: str, cond: bool, detail: str = "") -> None:
    OK.append(cond)
    print(f"[{'PASS' if cond else 'FAIL'}] {name} {detail}", flush=True)


def cuda_time(fn, repeats=200, warmup=20):
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(repeats):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        ts.append(a.elapsed_time(b) * 1e3)
    ts = np.asarray(ts)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def capture(fn, calls=1, warmup=3):
    """(graph, last output) of `calls` back-to-back calls of fn, after warm-up calls on a side
    stream (cuDNN's benchmark search and the allocator settle outside the capture)."""
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream().wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        for _ in range(calls):
            out = fn()
    return g, out


def graph_time(fn, repeats=200):
    """Median/p90 of a captured CUDA graph's replay: the launch gaps are gone."""
    g, out = capture(fn)
    return cuda_time(g.replay, repeats), g, out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sanitize", action="store_true")
    args = ap.parse_args()
    dev = torch.device("cuda")
    print(f"GPU {torch.cuda.get_device_name()}, torch {torch.__version__}, CUDA {torch.version.cuda}, "
          f"build {pm.build_info()}")
    sweeps = pointio.load_sample()
    pts_cpu = [torch.from_numpy(s) for s in sweeps]
    pts = [p.to(dev) for p in pts_cpu]
    g = torch.Generator().manual_seed(0)
    tf = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    for t in range(5):
        a = float(torch.rand(1, generator=g)) * 0.3
        tf[t, :2, :2] = torch.tensor([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        tf[t, :3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    grid = dict(voxel_size=(0.25, 0.25, 0.4), extents=(-32.0, 32.0, -32.0, 32.0, -3.0, 2.0))

    # --- voxel_scatter: CUDA == CPU bit for bit, every dtype/layout, list and indexed, with poses
    for dtype in (torch.uint8, torch.bool, torch.float32, torch.float16, torch.bfloat16):
        for layout in ("bev", "frames"):
            for transforms in (None, tf):
                c = torch.ops.priormotion.voxel_scatter(
                    pts_cpu, None, 5, transforms, list(grid["voxel_size"]), list(grid["extents"]), dtype, layout)
                d = torch.ops.priormotion.voxel_scatter(
                    pts, None, 5, None if transforms is None else transforms.to(dev),
                    list(grid["voxel_size"]), list(grid["extents"]), dtype, layout)
                check(f"voxel_scatter cuda==cpu {dtype} {layout} tf={transforms is not None}",
                      torch.equal(c, d.cpu()))
    cat = torch.cat(pts_cpu)
    idx = torch.cat([torch.full((len(p),), i, dtype=torch.int32) for i, p in enumerate(pts_cpu)])
    idx[::97] = 7  # out of range: dropped on both devices
    c = torch.ops.priormotion.voxel_scatter([cat], idx, 5, tf, list(grid["voxel_size"]), list(grid["extents"]), torch.uint8, "bev")
    d = torch.ops.priormotion.voxel_scatter([cat.to(dev)], idx.to(dev), 5, tf.to(dev), list(grid["voxel_size"]), list(grid["extents"]), torch.uint8, "bev")
    check("voxel_scatter indexed form cuda==cpu", torch.equal(c, d.cpu()))
    nasty = torch.tensor([[float("nan"), 0, 0], [float("inf"), 0, 0], [0, float("-inf"), 0],
                          [-32.0, 0, 0], [31.999998, 0, 0], [0.0, 0.0, 0.0]])
    c = torch.ops.priormotion.voxel_scatter([nasty], None, 1, None, list(grid["voxel_size"]), list(grid["extents"]), torch.uint8, "bev")
    d = torch.ops.priormotion.voxel_scatter([nasty.to(dev)], None, 1, None, list(grid["voxel_size"]), list(grid["extents"]), torch.uint8, "bev")
    check("voxel_scatter NaN/Inf/boundary cuda==cpu", torch.equal(c, d.cpu()), f"({int(c.sum())} cells)")
    empty = torch.zeros(0, 3, device=dev)
    e = torch.ops.priormotion.voxel_scatter([empty], None, 1, None, list(grid["voxel_size"]), list(grid["extents"]), torch.uint8, "bev")
    check("voxel_scatter empty cloud", e.shape == (1, 256, 256, 13) and int(e.sum()) == 0)
    shared = Path(os.environ.get("PRIORMOTION_SHARED", "../shared")) / "conformance/motionnet/nuscenes_sweeps_voxelized.npz"
    if shared.exists():
        ref = torch.from_numpy(np.load(shared)["bev"])
        d = pm.voxelize(sweeps, device=dev)
        check("voxelize on cuda == official conformance grid", torch.equal(d.cpu().bool(), ref))

    # --- motion_postprocess: CUDA == CPU bit for bit
    for dtype in (torch.float32, torch.float16, torch.bfloat16, torch.float64):
        gi = torch.Generator().manual_seed(1)
        inc = (torch.randn(2, 20, 2, 256, 256, generator=gi) * 0.03).to(dtype)
        cls = torch.randn(2, 5, 256, 256, generator=gi).to(dtype)
        st = torch.randn(2, 2, 256, 256, generator=gi).to(dtype)
        a = torch.ops.priormotion.motion_postprocess(inc, cls, st, 0.2)
        b = torch.ops.priormotion.motion_postprocess(inc.to(dev), cls.to(dev), st.to(dev), 0.2)
        check(f"motion_postprocess cuda==cpu {dtype}",
              torch.equal(a[0], b[0].cpu()) and torch.equal(a[1], b[1].cpu()),
              f"(kept {int(a[1].sum())})")
    inc_cl = inc.to(dev).float().permute(0, 1, 2, 4, 3).contiguous().permute(0, 1, 2, 4, 3)
    b2 = torch.ops.priormotion.motion_postprocess(inc_cl, cls.to(dev).float(), st.to(dev).float(), 0.2)
    a2 = motion_postprocess_reference(inc.float(), cls.float(), st.float())
    check("motion_postprocess cuda non-contiguous == reference", torch.equal(a2[0], b2[0].cpu()))
    z = torch.ops.priormotion.motion_postprocess(torch.zeros(0, 20, 2, 4, 4, device=dev),
                                                 torch.zeros(0, 5, 4, 4, device=dev),
                                                 torch.zeros(0, 2, 4, 4, device=dev), 0.2)
    check("motion_postprocess empty batch", z[0].shape == (0, 20, 2, 4, 4))
    if args.sanitize:
        return 0 if all(OK) else 1

    # --- opcheck on CUDA inputs, torch.compile fullgraph, CUDA graphs
    try:
        torch.library.opcheck(torch.ops.priormotion.voxel_scatter,
                              (pts, None, 5, tf.to(dev), [0.25, 0.25, 0.4], [-32.0, 32.0, -32.0, 32.0, -3.0, 2.0], torch.float16, "frames"))
        torch.library.opcheck(torch.ops.priormotion.motion_postprocess,
                              (inc.to(dev).float(), cls.to(dev).float(), st.to(dev).float(), 0.2))
        check("opcheck on CUDA inputs", True)
    except Exception as ex:  # noqa: BLE001
        check("opcheck on CUDA inputs", False, repr(ex)[:300])
    vs = lambda p: torch.ops.priormotion.voxel_scatter(p, None, 5, None, [0.25, 0.25, 0.4], [-32.0, 32.0, -32.0, 32.0, -3.0, 2.0], torch.float16, "frames")  # noqa: E731
    comp = torch.compile(vs, fullgraph=True)
    check("voxel_scatter under torch.compile(fullgraph=True)", torch.equal(comp(pts), vs(pts)))
    incd, clsd, std_ = inc.to(dev).float(), cls.to(dev).float(), st.to(dev).float()
    mp = torch.compile(lambda a, b, c: torch.ops.priormotion.motion_postprocess(a, b, c, 0.2), fullgraph=True)
    r = mp(incd, clsd, std_)
    check("motion_postprocess under torch.compile(fullgraph=True)",
          torch.equal(r[0], torch.ops.priormotion.motion_postprocess(incd, clsd, std_, 0.2)[0]))

    (med, p90), graph, out = graph_time(lambda: vs(pts))
    check("voxel_scatter in a CUDA graph: replay == eager", torch.equal(out, vs(pts)))
    print(f"voxel_scatter fp16 frames, graph replay: median {med:.1f} us, p90 {p90:.1f} us")
    med_e, p90_e = cuda_time(lambda: vs(pts))
    npts = sum(len(p) for p in pts)
    out_bytes = 5 * 13 * 256 * 256 * 2
    print(f"voxel_scatter fp16 frames, eager launch: median {med_e:.1f} us, p90 {p90_e:.1f} us; "
          f"{npts} points, {out_bytes / 1e6:.1f} MB written + {npts * 20 / 1e6:.1f} MB read "
          f"-> {(out_bytes + npts * 20) / (med * 1e-6) / 1e9:.0f} GB/s at the graph median")
    ref_fn = lambda: voxel_scatter_reference(pts, num_sweeps=5, dtype=torch.float16, layout="frames")  # noqa: E731
    try:
        med_r, p90_r = cuda_time(ref_fn, repeats=50, warmup=5)
        print(f"plain PyTorch voxel_scatter_reference on cuda: median {med_r:.1f} us, p90 {p90_r:.1f} us "
              f"-> ours (graph) {med_r / med:.1f}x faster")
    except Exception as ex:  # noqa: BLE001
        print(f"reference on cuda failed: {ex!r}"[:300])
    (mmed, mp90), _, _ = graph_time(lambda: torch.ops.priormotion.motion_postprocess(incd[:1], clsd[:1], std_[:1], 0.2))
    rmed, rp90 = cuda_time(lambda: motion_postprocess_reference(incd[:1], clsd[:1], std_[:1]), repeats=100)
    mb = (20 * 2 * 4 * 2 + 7 * 4 + 1) * 65536 / 1e6
    print(f"motion_postprocess B=1 graph replay: median {mmed:.1f} us, p90 {mp90:.1f} us "
          f"({mb:.1f} MB min traffic -> {mb / (mmed * 1e-6) / 1e3:.0f} GB/s); reference eager "
          f"{rmed:.1f} us -> {rmed / mmed:.1f}x")
    return 0 if all(OK) else 1


if __name__ == "__main__":
    sys.exit(main())
