# SPDX-License-Identifier: Apache-2.0
"""The runtime's own Python per frame on the CUDA engines' path (rt._predict_points with the engine
call stubbed), timed on the CPU with the bundled frame, then a cProfile of it. Session 15's
measurement of the per-stage class fix (bench/results/cpu-2core.md).

    python tools/python_layer_timing.py
"""
import sys, time, torch, cProfile, pstats
from pathlib import Path
ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]
import priormotion_rt as pm
from priormotion_rt.ops.voxel_scatter import check_sweeps
from bench_e2e import Models, batch_samples, load_inputs
samples = batch_samples(load_inputs(None), 1)
rt = pm.Runtime(Models().get("motionnet"), device="cpu", precision="fp32")
eng = rt.plan
pts = [p for p, _ in [check_sweeps(list(sw)) for sw in samples]]
with torch.inference_mode():
    last = eng.run_points(pts, None)
class Stub:
    def run_points(self, p, t, *c): return last
def f():
    with torch.inference_mode():
        return rt._predict_points(Stub(), samples, None)
for _ in range(200): f()
t = time.perf_counter(); n = 5000
for _ in range(n): f()
print("python", (time.perf_counter() - t) / n * 1e6, "us")
pr = cProfile.Profile(); pr.enable()
for _ in range(3000): f()
pr.disable(); pstats.Stats(pr).sort_stats("tottime").print_stats(14)
