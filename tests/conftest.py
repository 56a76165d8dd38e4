# SPDX-License-Identifier: Apache-2.0
"""Shared fixtures: where the outside-truth data lives, and device parametrisation.

The conformance fixtures and real LiDAR samples are read from ``$PRIORMOTION_SHARED`` or, by default,
``../shared`` beside the checkout. Tests that need them skip with the path they looked at.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PRIORMOTION_SHARED", REPO.parent / "shared"))

def randomise_bn(model: torch.nn.Module, seed: int = 0, bias: bool = True) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics and affine weights (fresh BN is the identity, which would
    leave BN folding untested); bias=False leaves the BN biases at zero. Returns model.eval()."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                if bias:
                    m.bias.copy_(torch.rand(n, generator=g) * 0.2 - 0.1)
    return model.eval()


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]


def cpu_flags() -> set:
    """This CPU's feature flags (/proc/cpuinfo; empty where it cannot be read): for skips that must
    match a kernel's own dispatch condition, e.g. {"avx512f", "avx512bw", "avx512vl"}."""
    try:
        with open("/proc/cpuinfo") as f:
            return set(f.read().split())
    except OSError:
        return set()


CPU_AVX512 = {"avx512f", "avx512bw", "avx512vl"} <= cpu_flags()  # common/avx512_load.h: supported()


def assert_frames_repeat(engine, bev, want, device: str, runs: int = 3) -> None:
    """engine.run_frame(bev) equals `want` bit for bit `runs` times over; on CUDA on a stream of
    the caller's (the first call captures the graph, the later ones replay it)."""
    stream = torch.cuda.Stream() if device == "cuda" else None
    for _ in range(runs):
        if stream is None:
            got = engine.run_frame(bev)
        else:
            with torch.cuda.stream(stream):
                got = engine.run_frame(bev.cuda())
            stream.synchronize()
        for a, b in zip(got, want):
            assert torch.equal(a, b)


def capture_cuda_graph(fn):
    """fn() captured in a CUDA graph after one warm-up call, both on a side stream (as capture
    needs): (the graph, the output tensors the replays overwrite)."""
    g = torch.cuda.CUDAGraph()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        fn()
        with torch.cuda.graph(g, stream=s):
            out = fn()
    torch.cuda.current_stream().wait_stream(s)
    return g, out


def shared_file(rel: str) -> Path:
    """Path of a file under shared/, or skip the test naming where it was looked for."""
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"shared fixture {p} not found (set PRIORMOTION_SHARED to the shared/ folder)")
    return p


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device and a CUDA build of the extension")
    config.addinivalue_line("markers", "slow: takes more than a few seconds on 2 CPU cores")


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="no CUDA device")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def conformance():
    """The official MotionNet inputs/outputs (numpy arrays), see shared/conformance/README.md."""
    import numpy as np
    return dict(np.load(shared_file("conformance/motionnet/motionnet_seed7_io.npz")))


@pytest.fixture(scope="session")
def conformance_checkpoint():
    return shared_file("conformance/motionnet/motionnet_seed7.pth")


@pytest.fixture(scope="session")
def conformance_sweeps():
    import numpy as np
    d = np.load(shared_file("conformance/motionnet/nuscenes_sweeps_voxelized.npz"))
    return [d[f"points_{i}"] for i in range(5)], d["bev"]
