# SPDX-License-Identifier: Apache-2.0
"""GPU proof for the engine and the issue-4 ops: upsample_concat, occupancy_conv, fsd_decode and
phase_shuffle CUDA vs their references; the C++ engine's MotionNet run_frame (graph and eager) and
the runtime's graph-captured PriorMotion frame vs eager; then (without --sanitize) frame timings.

    PRIORMOTION_SHARED=.fixtures python tools/gpu_check_engine.py [--sanitize]

--sanitize: only small correctness calls (for compute-sanitizer memcheck/racecheck).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gpu_check_ops import OK, check, cuda_time  # noqa: E402

import priormotion_rt as pm  # noqa: E402
from priormotion_rt import engine  # noqa: E402
from priormotion_rt.models import MotionNet  # noqa: E402
from priormotion_rt.models.priormotion import build_priormotion  # noqa: E402
from priormotion_rt.ops import (fsd_decode, fsd_decode_reference, occupancy_conv,  # noqa: E402
                                occupancy_conv_reference, phase_shuffle, phase_shuffle_reference,
                                upsample_concat, upsample_concat_reference)


def ops_small():
    g = torch.Generator().manual_seed(0)
    dev = "cuda"
    for dt in (torch.float32, torch.float16, torch.bfloat16):
        low = torch.randn(2, 24, 8, 12, generator=g).to(dev, dt)
        skip = torch.randn(6, 16, 16, 24, generator=g).to(dev, dt)
        got = upsample_concat(low, skip, 2, 3)
        check(f"upsample_concat {dt}", torch.equal(got, upsample_concat_reference(low, skip, 2, 3)))
        bev = (torch.rand(1, 5, 16, 24, 13, generator=g) < 0.1).to(dev)
        w, b = torch.randn(32, 13, 3, 3, generator=g).to(dev), torch.randn(32, generator=g).to(dev)
        got = occupancy_conv(bev, w, b, True, dt).double()
        ref = occupancy_conv_reference(bev, w, b, True, torch.float64)
        check(f"occupancy_conv {dt}", (got - ref).abs().max().item() <= (1e-4 if dt == torch.float32 else 0.1))
        corners = torch.randn(1, 16 * 8, 9, 9, generator=g).to(dev, dt)
        base = torch.randn(1, 8, 32, 32, generator=g).to(dev, dt)
        fw, fb = torch.randn(5, 8, generator=g).to(dev, dt), torch.randn(5, generator=g).to(dev, dt)
        got = fsd_decode(corners, base, fw, fb, 4).double()
        ref = fsd_decode_reference(corners, base, fw, fb, 4).double()
        check(f"fsd_decode {dt}", (got - ref).abs().max().item() <= (1e-4 if dt == torch.float32 else 0.1))
        if dt == torch.float32:
            c2 = torch.randn(1, 4 * 8, 9, 9, generator=g).to(dev)
            check("phase_shuffle fp32", torch.equal(phase_shuffle(c2, 2), phase_shuffle_reference(c2, 2)))


def engine_small():
    torch.manual_seed(0)
    net = MotionNet().eval()
    bev = torch.rand(1, 5, 32, 32, 13) < 0.05
    for prec in ("fp32", "fp16", "bf16"):
        graphed = engine.CppMotionNetPlan(net, pm.runtime.PRECISIONS[prec], "cuda")
        eager = engine.CppMotionNetPlan(net, pm.runtime.PRECISIONS[prec], "cuda", cuda_graph=False)
        with torch.inference_mode():
            a, b = graphed.frame(bev), graphed.frame(bev.cuda())
            c = eager.frame(bev)
        check(f"engine run_frame graph == eager {prec}", all(torch.equal(x, y) for x, y in zip(a, c)))
        check(f"engine run_frame host input == device input {prec}",
              all(torch.equal(x, y) for x, y in zip(a, b)))
    from priormotion_rt.pointio import load_sample
    sweeps = load_sample()
    pts = [torch.from_numpy(x) for x in sweeps]
    plan = engine.CppMotionNetPlan(net, torch.float16, "cuda")
    with torch.inference_mode():
        for frame in range(2):  # the second reuses the pinned buffer
            grid = plan.voxelize([pts, pts[::-1]])
            check(f"engine voxelize (pinned pack, device scatter) == pm.voxelize, frame {frame}",
                  torch.equal(grid[0].cpu(), pm.voxelize(sweeps))
                  and torch.equal(grid[1].cpu(), pm.voxelize(sweeps[::-1])))
        a, b = plan.run_points([pts]), plan.frame(pm.voxelize(sweeps)[None].bool())
        check("engine run_points == run_frame of pm.voxelize (as bool) fp16", all(torch.equal(x, y) for x, y in zip(a, b)))
    model = build_priormotion(seed=3).eval()
    pbev = torch.rand(1, 5, 64, 64, 13) < 0.05
    a = pm.Runtime(model, device="cuda", precision="fp16").predict_bev(pbev)
    rt = pm.Runtime(model, device="cuda", precision="fp16", cuda_graph=False)
    b = rt.predict_bev(pbev)
    check("priormotion runtime graph == eager fp16", torch.equal(a.displacement, b.displacement),
          f"max diff {(a.increments - b.increments).abs().max().item():.3g}")


def timings():
    from priormotion_rt.pointio import load_sample
    for kind in ("motionnet", "priormotion"):
        torch.manual_seed(0)
        model = (MotionNet() if kind == "motionnet" else build_priormotion(seed=0)).eval()
        bev = torch.rand(1, 5, 256, 256, 13) < 0.01
        for prec in ("fp16", "bf16", "fp32"):
            rt = pm.Runtime(model, device="cuda", precision=prec)
            dbev = bev.cuda()
            med, p90 = cuda_time(lambda: rt.predict_bev(dbev), repeats=100, warmup=10)
            print(f"{kind} {prec} runtime predict_bev (graph): median {med / 1e3:.3f} ms p90 {p90 / 1e3:.3f} ms")
            if kind == "motionnet" and prec == "fp16":
                print("\n".join(rt.plan.report()))
            if kind == "priormotion":
                print(rt.graph_log)
        if kind == "priormotion" and hasattr(pm._native._C, "PriorMotionEngine"):
            sd = {k: v.detach().cpu() for k, v in model.state_dict().items()}
            for prec in ("fp16", "bf16"):
                try:
                    eng = pm._native._C.PriorMotionEngine(model.config.to_dict(), sd, prec, "cuda")
                    dbev = bev.cuda()
                    with torch.inference_mode():
                        a = eng.run_frame(dbev)
                        b = pm.Runtime(model, device="cuda", precision=prec).predict_bev(dbev)
                        med, p90 = cuda_time(lambda: eng.run_frame(dbev), repeats=100, warmup=10)
                    err = (a[2] - b.increments).abs().max().item()
                    print(f"priormotion {prec} C++ PriorMotionEngine run_frame (graph): median "
                          f"{med / 1e3:.3f} ms p90 {p90 / 1e3:.3f} ms; max |increments - runtime| {err:.3g}")
                    if prec == "fp16":
                        print("\n".join(eng.report()))
                except Exception as e:  # noqa: BLE001
                    print(f"priormotion {prec} C++ PriorMotionEngine failed: {type(e).__name__}: {e}"[:2000])
        ref = model.cuda()
        with torch.inference_mode():
            med, p90 = cuda_time(lambda: ref(bev.cuda()), repeats=20, warmup=3)
        print(f"{kind} fp32 eager reference model: median {med / 1e3:.3f} ms p90 {p90 / 1e3:.3f} ms")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sanitize", action="store_true")
    args = ap.parse_args()
    ops_small()
    engine_small()
    if not args.sanitize:
        timings()
    print(f"{sum(OK)} PASS, {len(OK) - sum(OK)} FAIL")
    return 0 if all(OK) else 1


if __name__ == "__main__":
    sys.exit(main())
