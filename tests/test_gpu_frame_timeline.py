# SPDX-License-Identifier: Apache-2.0
"""tools/gpu_frame_timeline.py (where an end-to-end CUDA frame's wall time goes, host and GPU on
the profiler's one clock): its split of a chrome trace into per-frame parts, on synthetic traces,
so the tool's arithmetic is right when a device session runs it."""
import sys

import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "tools"))
import gpu_frame_timeline as tl  # noqa: E402


def _x(name, ts, dur, cat="cpu_op"):
    return {"ph": "X", "name": name, "ts": ts, "dur": dur, "cat": cat}


def test_frame_parts_splits_each_frame():
    events = [
        _x("pmrt_frame", 0.0, 1500.0),
        _x("cudaGraphLaunch", 120.0, 40.0, "cuda_runtime"),
        _x("mark_mapped_cells_kernel", 150.0, 5.0, "kernel"),
        _x("some_kernel", 300.0, 1100.0, "kernel"),
        _x("Memset", 200.0, 2.0, "gpu_memset"),
        _x("pmrt_frame", 2000.0, 1000.0),
        _x("cudaGraphLaunch_v10000", 2050.0, 10.0, "cuda_runtime"),
        _x("k", 2070.0, 900.0, "kernel"),
        _x("unrelated", 5000.0, 10.0, "kernel"),  # outside every frame
    ]
    parts = tl.frame_parts(events)
    assert len(parts) == 2
    a, b = parts
    assert a == pytest.approx({"to launch": 120.0, "launch call": 40.0, "launch->gpu": 30.0,
                               "gpu span": 1250.0, "gpu->host": 100.0, "frame": 1500.0})
    assert b == pytest.approx({"to launch": 50.0, "launch call": 10.0, "launch->gpu": 20.0,
                               "gpu span": 900.0, "gpu->host": 30.0, "frame": 1000.0})


def test_frames_without_a_launch_or_gpu_work_are_left_out():
    events = [_x("pmrt_frame", 0.0, 100.0), _x("k", 10.0, 5.0, "kernel"),       # no launch
              _x("pmrt_frame", 200.0, 100.0), _x("cudaGraphLaunch", 210.0, 5.0, "cuda_runtime")]  # no kernel
    assert tl.frame_parts(events) == []
