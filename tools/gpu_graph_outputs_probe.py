# SPDX-License-Identifier: Apache-2.0
"""Does a fresh-output CUDA-graph frame really write its own tensors? (MotionNet engine, fp16.)

For each grid size: the graph's buffers are filled with frame b (copy_outputs=False), then a fresh
frame of a runs. The fresh tensors must equal the eager engine's frame of a, and the graph's
buffers must still hold b. Prints one line per size and a final "RESULT <mode> OK|FAIL", where
mode is $PRIORMOTION_GRAPH_RETARGET (how the retarget reaches the instantiated graph, see
ops/motion_heads/cuda/motion_heads_kernel.cu). Also the host time of a fresh frame's call.

    PRIORMOTION_GRAPH_RETARGET=exec python tools/gpu_graph_outputs_probe.py

It sets PRIORMOTION_GRAPH_OUTPUTS=write itself (the engine's retarget is off by default).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from priormotion_rt import _native  # noqa: E402
from priormotion_rt.models import MotionNet  # noqa: E402


def bev(h, w, seed):
    return (torch.rand(1, 5, h, w, 13, generator=torch.Generator().manual_seed(seed)) < 0.08).cuda()


def main() -> int:
    os.environ["PRIORMOTION_GRAPH_OUTPUTS"] = "write"  # read by the engine at each capture
    mode = os.environ.get("PRIORMOTION_GRAPH_RETARGET", "exec")
    torch.manual_seed(0)
    sd = MotionNet().state_dict()
    ok = True
    with torch.inference_mode():
        for h, w in ((32, 48), (256, 256)):
            eng = _native._C.MotionNetEngine(sd, "fp16", "cuda")
            eager = _native._C.MotionNetEngine(sd, "fp16", "cuda", cuda_graph=False)
            a, b = bev(h, w, 1), bev(h, w, 2)
            ra = [t.clone() for t in eager.run_frame(a)]
            buf = eng.run_frame(b, copy_outputs=False)
            gb = [t.clone() for t in buf]
            fa = eng.run_frame(a)
            torch.cuda.synchronize()
            written = max((x.float() - y.float()).abs().max().item() for x, y in zip(fa, ra))
            untouched = all(torch.equal(x, y) for x, y in zip(buf, gb))
            n = 50
            t0 = time.perf_counter()
            for _ in range(n):
                eng.run_frame(a)
            host_us = (time.perf_counter() - t0) / n * 1e6
            torch.cuda.synchronize()
            line = next((l for l in eng.report() if "fresh outputs" in l), "no graph line")
            good = written < 1e-2 and untouched
            ok = ok and good
            print(f"{mode} {h}x{w}: fresh vs eager max|d| {written:.3g}, graph buffers untouched "
                  f"{untouched}, host {host_us:.1f} us/frame call; {'ok' if good else 'FAIL'}; "
                  f"{line.split(';')[-1].strip()}", flush=True)
    print(f"RESULT {mode} {'OK' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
