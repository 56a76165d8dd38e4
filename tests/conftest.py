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


# The kernels' own conditions (common/avx512_load.h, common/avx2_vec.h: supported()): the CPU's
# flags and ATen's CPU capability (ATEN_CPU_CAPABILITY=avx2 / default selects the narrower paths).
_ATEN_CAPABILITY = torch.backends.cpu.get_cpu_capability()
CPU_AVX512 = {"avx512f", "avx512bw", "avx512vl"} <= cpu_flags() and _ATEN_CAPABILITY == "AVX512"
CPU_AVX2 = {"avx2", "fma", "f16c"} <= cpu_flags() and _ATEN_CAPABILITY in ("AVX2", "AVX512")

# The CPU kernels' vector widths, as ATEN_CPU_CAPABILITY values: each runs in a fresh process
# (ATen and the kernels read it once), skipped where this CPU lacks the instructions.
ISA_CAPABILITIES = [
    pytest.param("default", id="portable"),
    pytest.param("avx2", id="avx2", marks=pytest.mark.skipif(
        not {"avx2", "fma", "f16c"} <= cpu_flags(), reason="the CPU lacks AVX2/FMA/F16C")),
    pytest.param("avx512", id="avx512", marks=pytest.mark.skipif(  # ATen's AVX512 needs DQ too
        not {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= cpu_flags(),
        reason="the CPU lacks AVX-512 F/BW/VL/DQ")),
]


def run_under_capability(capability: str, code: str, timeout: float = 180) -> None:
    """Runs code (Python, with tests/ importable) in a fresh process with ATEN_CPU_CAPABILITY set,
    after checking that ATen took it; the code must print "ok" last."""
    import subprocess
    import sys
    import textwrap
    head = ("import sys, torch; sys.path.insert(0, %r)\n"
            "assert torch.backends.cpu.get_cpu_capability() == %r, "
            "torch.backends.cpu.get_cpu_capability()\n" % (str(REPO / "tests"), capability.upper()))
    r = subprocess.run([sys.executable, "-c", head + textwrap.dedent(code)], cwd=REPO,
                       env=dict(os.environ, ATEN_CPU_CAPABILITY=capability), capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), (r.stdout[-1000:], r.stderr[-3000:])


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


def step_maps(b: int, t: int, shape: tuple, layout: str, dtype, device, seed: int = 1):
    """Random maps of t steps as (B, T, *shape) in a layout the FSD decode ops read: "bt" (each map
    channels-last, maps in (b, t) order), "tb" (a (T, B) buffer transposed: the engine's batched
    conv over the rollout), "nchw" (plain contiguous: copied once by the op)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(t * b, *shape, generator=g, dtype=torch.float64).to(device, dtype)
    if layout == "tb":
        return x.contiguous(memory_format=torch.channels_last).view(t, b, *shape).transpose(0, 1)
    if layout == "bt":
        return x.contiguous(memory_format=torch.channels_last).view(b, t, *shape)
    return x.view(b, t, *shape)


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
