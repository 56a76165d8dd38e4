# SPDX-License-Identifier: Apache-2.0
"""Nsight Compute over the fused first layers and heads of MotionNet at their engine shapes: why
they sit 5-10x above their floors (bench/results/nvidia-h200.md, session 7). One GPU call:

    ncu --kernel-name regex:'tiled_kernel|occupancy_stem_kernel|motion_heads_kernel' \
        --launch-skip 3 --launch-count 3 --section SpeedOfLight --section Occupancy \
        --section LaunchStats --section WarpStateStats --section MemoryWorkloadAnalysis \
        --section SchedulerStats python tools/gpu_ncu_fused.py > $OUT/ncu_fused.txt

Each op runs 4 times (the first 3 launches of each kernel are skipped by the ncu line above, so
the profiled launch finds warm caches as in a graph replay). Without ncu it prints CUDA-event
times of the same calls.
"""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from kernel_cases import _bundled_bev  # noqa: E402

from priormotion_rt.ops import motion_heads, occupancy_conv, occupancy_stem  # noqa: E402


def main() -> None:
    dev, dt = torch.device("cuda"), torch.float16
    g = torch.Generator().manual_seed(0)
    bev = _bundled_bev(dev)
    w1, b1 = (torch.randn(32, 13, 3, 3, generator=g) / 6).to(dev), torch.zeros(32, device=dev)
    w2 = (torch.randn(32, 32, 3, 3, generator=g) / 17).to(dev, dt).contiguous(memory_format=torch.channels_last)
    b2 = torch.zeros(32, device=dev)
    feats = torch.relu(torch.randn(1, 32, 256, 256, generator=g)).to(dev, dt).contiguous(
        memory_format=torch.channels_last)
    hw1 = (torch.randn(96, 32, 3, 3, generator=g) / 12).to(dev, dt).contiguous(memory_format=torch.channels_last)
    hw2 = (torch.randn(47, 96, 1, 1, generator=g) / 8).to(dev, dt)
    hb1, hb2 = torch.zeros(96, device=dev), torch.zeros(47, device=dev)
    calls = {
        "occupancy_conv": lambda: occupancy_conv(bev, w1, b1, True, dt, backend="native"),
        "occupancy_stem": lambda: occupancy_stem(bev, w1, b1, w2, b2, dt, backend="native"),
        "motion_heads": lambda: motion_heads(feats, hw1, hb1, hw2, hb2, 5, backend="native"),
    }
    for name, fn in calls.items():
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        times = []
        for _ in range(4):
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end))
        print(f"{name}: {', '.join(f'{t * 1e3:.1f}' for t in times)} us (CUDA events, eager)")


if __name__ == "__main__":
    main()
