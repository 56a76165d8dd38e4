# SPDX-License-Identifier: Apache-2.0
"""Does a fresh-output CUDA-graph frame really write its own tensors, and what does it save?
(MotionNet engine, fp16.)

For each grid size, with the default PRIORMOTION_GRAPH_OUTPUTS (motion_heads writes fresh frames
itself through its output table) and with "clone": the graph is captured on input c, the graph's
own frame of a (copy_outputs=False) is cloned as the reference, the allocator's free blocks are
filled with NaN, the buffers are filled with frame b, then a fresh frame of a runs. No freed block
ever held a's outputs, so an unwritten fresh tensor cannot pass: the fresh tensors must equal the
reference exactly, and also the eager engine's frame. Whether the graph's buffers still hold b is
printed, not required: the graph's pool lends their memory to earlier kernels' intermediates.
Then the host time of a fresh frame's call and the time per frame of back-to-back fresh frames
(synchronised at the end). Prints one line per case and "RESULT OK|FAIL".

    python tools/gpu_graph_outputs_probe.py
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
    torch.manual_seed(0)
    sd = MotionNet().state_dict()
    ok = True
    with torch.inference_mode():
        for h, w in ((32, 48), (256, 256)):
            a, b, c = bev(h, w, 1), bev(h, w, 2), bev(h, w, 3)
            eager = _native._C.MotionNetEngine(sd, "fp16", "cuda", cuda_graph=False)
            ra = eager.run_frame(a)  # kept: a freed block never holds a's outputs
            for mode in ("write", "clone"):
                os.environ["PRIORMOTION_GRAPH_OUTPUTS"] = mode  # read by the engine at each capture
                eng = _native._C.MotionNetEngine(sd, "fp16", "cuda")
                eng.run_frame(c)
                ga = [t.clone() for t in eng.run_frame(a, copy_outputs=False)]
                poison = [torch.full(t.shape, float("nan"), device="cuda").to(t.dtype) for t in ga]
                del poison
                buf = eng.run_frame(b, copy_outputs=False)
                gb = [t.clone() for t in buf]
                fa = eng.run_frame(a)
                torch.cuda.synchronize()
                same = all(torch.equal(x, y) for x, y in zip(fa, ga))
                written = max((x.float() - y.float()).abs().max().item() for x, y in zip(fa, ra))
                untouched = all(torch.equal(x, y) for x, y in zip(buf, gb))
                n = 200
                torch.cuda.synchronize()
                t0 = time.perf_counter()
                host = 0.0
                for _ in range(n):
                    t1 = time.perf_counter()
                    out = eng.run_frame(a)
                    host += time.perf_counter() - t1
                    del out
                torch.cuda.synchronize()
                per_frame = (time.perf_counter() - t0) / n * 1e6
                line = next((l for l in eng.report() if "fresh outputs" in l), "no graph line")
                good = same and written < 1e-2
                ok = ok and good
                print(f"{mode} {h}x{w}: fresh == graph frame {same}, vs eager max|d| {written:.3g}, "
                      f"graph buffers still b {untouched}; host {host / n * 1e6:.1f} us/call, back-to-back {per_frame:.1f} "
                      f"us/frame; {'ok' if good else 'FAIL'}; {line.split(';')[-1].strip()}",
                      flush=True)
    print(f"RESULT {'OK' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
