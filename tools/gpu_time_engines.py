# SPDX-License-Identifier: Apache-2.0
"""Quick CUDA-event timings of the C++ engines' run_frame (graph replay) at 256 x 256, batch 1,
against the Python runtime's frame (a short probe for a nearly spent device budget; the full
numbers come from bench/bench_e2e.py)."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gpu_check_ops import cuda_time  # noqa: E402

import priormotion_rt as pm  # noqa: E402
from priormotion_rt.models import MotionNet  # noqa: E402
from priormotion_rt.models.priormotion import build_priormotion  # noqa: E402

bev = (torch.rand(1, 5, 256, 256, 13) < 0.01).cuda()
torch.manual_seed(0)
mn = MotionNet().eval()
pmod = build_priormotion(seed=0).eval()
sd = {k: v.detach().cpu() for k, v in pmod.state_dict().items()}
with torch.inference_mode():
    for prec in ("fp16", "bf16", "fp32"):
        e = pm._native._C.MotionNetEngine({k: v for k, v in mn.state_dict().items()}, prec, "cuda")
        med, p90 = cuda_time(lambda: e.run_frame(bev), repeats=100, warmup=5)
        print(f"MotionNetEngine {prec} run_frame: median {med / 1e3:.3f} ms p90 {p90 / 1e3:.3f} ms")
        try:
            p = pm._native._C.PriorMotionEngine(pmod.config.to_dict(), sd, prec, "cuda")
            med, p90 = cuda_time(lambda: p.run_frame(bev), repeats=100, warmup=5)
            rt = pm.Runtime(pmod, device="cuda", precision=prec)
            a, b = p.run_frame(bev), rt.predict_bev(bev)
            err = (a[2] - b.increments).abs().max().item()
            print(f"PriorMotionEngine {prec} run_frame: median {med / 1e3:.3f} ms p90 {p90 / 1e3:.3f} ms; "
                  f"max |increments - runtime| {err:.3g}")
            if prec == "fp16":
                print("\n".join(p.report()))
        except Exception as ex:  # noqa: BLE001
            print(f"PriorMotionEngine {prec} failed: {type(ex).__name__}: {ex}"[:1500])
