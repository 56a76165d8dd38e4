# SPDX-License-Identifier: Apache-2.0
"""The engines' raw-point entries (csrc/engine/point_staging.h): voxelize(samples) equals
pm.voxelize bit for bit (host and device points, poses, batches, empty and NaN sweeps) and
run_points(samples) equals run_frame(pm.voxelize(...) as bool) bit for bit, on the CPU and CUDA; bad input
names the sample and sweep."""
import numpy as np
import pytest
import torch

import priormotion_rt as pm
from priormotion_rt import _native
from priormotion_rt.frozen import supports_packing
from priormotion_rt.models import MotionNet
from priormotion_rt.models.priormotion import build_priormotion

from conftest import DEVICES

pytestmark = pytest.mark.skipif(
    not _native.available() or not hasattr(_native._C, "MotionNetEngine")
    or not supports_packing(torch.device("cpu"), torch.float32),
    reason="extension without the C++ engine, or torch without oneDNN")


def _sweeps(seed=0, n=(3000, 2500, 0, 4000, 3500), cols=5):
    """5 clouds over and beyond the grid (x, y in [-40, 40] m, z in [-4, 3] m), one empty."""
    g = np.random.default_rng(seed)
    out = []
    for k in n:
        xyz = np.c_[g.uniform(-40, 40, (k, 2)), g.uniform(-4, 3, (k, 1))]
        out.append(np.c_[xyz, g.uniform(0, 1, (k, cols - 3))].astype(np.float32))
    return out


def _poses(seed=1):
    g = np.random.default_rng(seed)
    tf = np.tile(np.eye(4), (5, 1, 1))
    for t in range(5):
        a = g.uniform(-0.2, 0.2)
        tf[t, :2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        tf[t, :3, 3] = g.uniform(-2, 2, 3)
    return tf


@pytest.fixture(scope="module")
def mn_engine():
    def make(device, precision="fp32"):
        if device == "cuda" and not _native._C.build_info()["with_cuda"]:
            pytest.skip("extension built without CUDA")
        torch.manual_seed(0)
        return _native._C.MotionNetEngine(MotionNet().eval().state_dict(), precision, device)
    return make


def _t(arrays, device="cpu"):
    return [torch.from_numpy(a).to(device) for a in arrays]


@pytest.mark.parametrize("device", DEVICES)
def test_voxelize_equals_pm_voxelize(mn_engine, device):
    eng = mn_engine(device)
    a, b = _sweeps(0), _sweeps(1, n=(100, 0, 0, 50, 7000), cols=3)
    tf_a, tf_b = _poses(1), _poses(2)
    # One sample, host points.
    got = eng.voxelize([_t(a)])
    assert got.shape == (1, 5, 256, 256, 13) and got.dtype == torch.uint8
    assert got.device.type == device
    assert torch.equal(got[0].cpu(), pm.voxelize(a))
    # Two samples with poses ((B, 5, 4, 4)), host points with 5 and 3 columns.
    got = eng.voxelize([_t(a), _t(b)], torch.from_numpy(np.stack([tf_a, tf_b])))
    assert torch.equal(got[0].cpu(), pm.voxelize(a, tf_a))
    assert torch.equal(got[1].cpu(), pm.voxelize(b, tf_b))
    # One sample's (5, 4, 4) poses; float32 poses widen to float64 as pm.voxelize does.
    got = eng.voxelize([_t(a)], torch.from_numpy(tf_a.astype(np.float32)))
    assert torch.equal(got[0].cpu(), pm.voxelize(a, tf_a.astype(np.float32)))
    # Non-contiguous (a column slice of a wider array) and device-resident sweeps, mixed.
    wide = [np.c_[x, np.zeros((len(x), 2), np.float32)] for x in a]
    mixed = [torch.from_numpy(w)[:, :5] for w in wide]
    mixed[1], mixed[3] = mixed[1].to(device), mixed[3].to(device)
    assert torch.equal(eng.voxelize([mixed])[0].cpu(), pm.voxelize(a))
    # A batch of 4 with poses: 20 sweeps in one voxel_scatter call (two CUDA launches of <= 16).
    many = [_sweeps(10 + i, n=(300 + i, 0, 90, 2000, 40)) for i in range(4)]
    poses = np.stack([_poses(20 + i) for i in range(4)])
    got = eng.voxelize([_t(x) for x in many], torch.from_numpy(poses))
    assert got.shape == (4, 5, 256, 256, 13)
    for i in range(4):
        assert torch.equal(got[i].cpu(), pm.voxelize(many[i], poses[i])), i


@pytest.mark.parametrize("device", DEVICES)
def test_voxelize_drops_non_finite_points_like_pm_voxelize(mn_engine, device):
    eng = mn_engine(device)
    a = _sweeps(3)
    a[0][::7, 0] = np.nan
    a[3][::5, 2] = np.inf
    a[4][::3, 1] = -np.inf
    got = eng.voxelize([_t(a)])[0].cpu()
    assert torch.equal(got, pm.voxelize(a))
    assert got.sum() > 0


@pytest.mark.parametrize("device", DEVICES)
def test_pinned_buffer_reuse_across_frames_of_different_sizes(mn_engine, device):
    """The packed buffer grows and is reused: each frame's grid is its own cloud's."""
    eng = mn_engine(device)
    clouds = [_sweeps(s, n=(k, k // 2, 3 * k, 10, k)) for s, k in enumerate((500, 20000, 1000, 40000))]
    grids = [eng.voxelize([_t(c)]) for c in clouds]
    for c, g in zip(clouds, grids):
        assert torch.equal(g[0].cpu(), pm.voxelize(c))


@pytest.mark.parametrize("device", DEVICES)
def test_chunked_copy_of_a_large_batch_with_poses(mn_engine, device):
    """On CUDA more than 256k host rows are packed and copied in chunks of max(128k, rows / 8)
    rows (the copy of one chunk overlapping the pack of the next), then the poses: 2 samples of 5
    sweeps, 307k rows in 3 chunks whose edges fall inside sweeps, with a device-resident sweep
    between host ones. (The pinned-reuse test's clouds stay at one chunk.)"""
    eng = mn_engine(device)
    big = [_sweeps(40 + i, n=(31000, 29000 + i, 0, 33000, 60500)) for i in range(2)]
    poses = np.stack([_poses(50 + i) for i in range(2)])
    pts = [_t(x) for x in big]
    pts[1][1] = pts[1][1].to(device)
    got = eng.voxelize(pts, torch.from_numpy(poses))
    for i in range(2):
        assert torch.equal(got[i].cpu(), pm.voxelize(big[i], poses[i])), i


@pytest.mark.parametrize("device", DEVICES)
def test_run_points_equals_run_frame_of_the_grid(mn_engine, device):
    precision = "fp16" if device == "cuda" else "fp32"
    eng = mn_engine(device, precision)
    a, b = _sweeps(4), _sweeps(5)
    tf = torch.from_numpy(np.stack([_poses(3), _poses(4)]))
    got = eng.run_points([_t(a), _t(b)], tf)
    want = eng.run_frame(torch.stack([pm.voxelize(a, tf[0]), pm.voxelize(b, tf[1])]).bool())
    for g, w in zip(got, want):
        assert g.device.type == device and torch.equal(g, w)


@pytest.mark.parametrize("device", DEVICES)
def test_run_points_frame_loop_bins_each_frame_into_the_graph_input(mn_engine, device):
    """On CUDA, from the second frame on, run_points bins straight into the captured graph's input
    buffer (no grid copy). A loop over clouds of different sizes, one with poses, gives each frame
    run_frame's result for its own grid; grids that voxelize() returned before are never that
    buffer, so the loop does not overwrite them."""
    precision = "fp16" if device == "cuda" else "fp32"
    eng = mn_engine(device, precision)
    clouds = [_sweeps(60 + i, n=(800 * (i + 1), 300, 0, 4000 - 900 * i, 2500)) for i in range(4)]
    tfs = [None, None, torch.from_numpy(_poses(9)), None]
    kept = [eng.voxelize([_t(c)]) for c in clouds[:2]]
    for c, tf in zip(clouds, tfs):
        got = eng.run_points([_t(c)], tf)
        grid = pm.voxelize(c, None if tf is None else tf.numpy())
        assert torch.equal(eng.voxelize([_t(c)], tf)[0].cpu(), grid)
        want = eng.run_frame(grid[None].bool())
        for g, w in zip(got, want):
            assert torch.equal(g, w)
    for c, k in zip(clouds, kept):
        assert torch.equal(k[0].cpu(), pm.voxelize(c))


@pytest.mark.parametrize("device", DEVICES)
def test_priormotion_run_points_equals_run_frame_of_the_grid(device):
    if device == "cuda" and not _native._C.build_info()["with_cuda"]:
        pytest.skip("extension built without CUDA")
    if not hasattr(_native._C, "PriorMotionEngine"):
        pytest.skip("extension without the C++ PriorMotion engine")
    m = build_priormotion(seed=3).eval()
    sd = {k: v.detach() for k, v in m.state_dict().items()}
    eng = _native._C.PriorMotionEngine(m.config.to_dict(), sd, "fp16" if device == "cuda" else "fp32",
                                       device)
    a = _sweeps(6)
    got = eng.run_points([_t(a)])
    want = eng.run_frame(pm.voxelize(a)[None].bool())
    for g, w in zip(got, want):
        assert torch.equal(g, w)


@pytest.mark.cuda
@pytest.mark.parametrize("model", ["motionnet", "priormotion"])
def test_cuda_points_graph_frames_back_to_back(mn_engine, monkeypatch, model):
    """On CUDA with graphs, run_points bins into mapped page-locked memory that the frame's graph
    reads in its first kernel (FrameRunner::run_points): frames queued back to back without a
    sync (the host waits for the last frame's prologue before it bins again), clouds of different
    sizes (one beyond the buffer's first 65,536 cells: reallocated, the graph captured again),
    poses, a batch of 2, fresh and reused outputs, a device sweep (the old path): each equals
    run_frame of its own grid, and the old path ($PRIORMOTION_POINTS_GRAPH=0 asks for it; the new
    one is the default since racecheck ran clean over its kernel, session 31)."""
    monkeypatch.delenv("PRIORMOTION_POINTS_GRAPH", raising=False)
    if model == "motionnet":
        eng = mn_engine("cuda", "fp16")
    else:
        if not hasattr(_native._C, "PriorMotionEngine"):
            pytest.skip("extension without the C++ PriorMotion engine")
        m = build_priormotion(seed=3).eval()
        sd = {k: v.detach() for k, v in m.state_dict().items()}
        eng = _native._C.PriorMotionEngine(m.config.to_dict(), sd, "fp16", "cuda")
    sizes = [(3000, 2500, 0, 4000, 3500), (200, 0, 0, 0, 10), (30000, 20000, 10000, 15000, 5000),
             (9000, 100, 4000, 0, 7000), (1, 1, 1, 1, 1)]
    clouds = [_sweeps(70 + i, n=n) for i, n in enumerate(sizes)]
    tfs = [None, torch.from_numpy(_poses(11)), None, torch.from_numpy(_poses(12)), None]
    got = [eng.run_points([_t(c)], tf) for c, tf in zip(clouds, tfs)]  # no sync between frames
    torch.cuda.synchronize()
    assert any("raw points" in line for line in eng.report())
    grids = [pm.voxelize(c, None if tf is None else tf.numpy()) for c, tf in zip(clouds, tfs)]
    for i, (frame, grid) in enumerate(zip(got, grids)):
        want = eng.run_frame(grid[None].bool())
        for g, w in zip(frame, want):
            assert torch.equal(g, w), i
    # Reused outputs (the graph's buffers), then a batch of 2 (its own graph).
    reused = [t.clone() for t in eng.run_points([_t(clouds[0])], None, False)]
    for g, w in zip(reused, eng.run_frame(grids[0][None].bool())):
        assert torch.equal(g, w)
    pair = eng.run_points([_t(clouds[3]), _t(clouds[1])], torch.stack([tfs[3], tfs[1]]))
    for g, w in zip(pair, eng.run_frame(torch.stack([grids[3], grids[1]]).bool())):
        assert torch.equal(g, w)
    # A device-resident sweep takes the old path; so does every frame with the switch off.
    mixed = _t(clouds[2])
    mixed[1] = mixed[1].cuda()
    for g, w in zip(eng.run_points([mixed]), eng.run_frame(grids[2][None].bool())):
        assert torch.equal(g, w)
    monkeypatch.setenv("PRIORMOTION_POINTS_GRAPH", "0")
    for g, w in zip(eng.run_points([_t(clouds[3])], tfs[3]), got[3]):
        assert torch.equal(g, w)


@pytest.mark.parametrize("device", DEVICES)
def test_bad_points_name_the_sample_and_sweep(mn_engine, monkeypatch, device):
    eng = mn_engine(device)
    a = _t(_sweeps(7))
    bad = [
        ([a[:4]], None, r"each sample must hold 5 sweeps .* samples\[0\] holds 4"),
        ([a, a[:3]], None, r"samples\[1\] holds 3"),
        ([], None, "at least one sample"),
        ([[a[0].double()] + a[1:]], None, r"samples\[0\]\[0\] must be \(N, >= 3\) float32"),
        ([a[:2] + [a[2][:, :2]] + a[3:]], None, r"samples\[0\]\[2\] must be \(N, >= 3\)"),
        ([a[:4] + [a[4][None]]], None, r"samples\[0\]\[4\] must be \(N, >= 3\)"),
        ([a], torch.zeros(2, 5, 4, 4), r"transforms must be \(B, T, 4, 4\) = \(1, 5, 4, 4\)"),
        ([a], torch.zeros(5, 4, 4, dtype=torch.int64), r"transforms must be .* floating"),
        ([a], torch.full((5, 4, 4), float("nan"), dtype=torch.float64), "transforms must be finite"),
    ]
    if device == "cuda" and torch.cuda.device_count() > 1:
        bad.append(([a[:4] + [a[4].to("cuda:1")]], None, r"samples\[0\]\[4\] must be on the CPU or on"))
    for samples, tf, match in bad:
        with pytest.raises(RuntimeError, match=match):
            eng.voxelize(samples, tf)
        with pytest.raises(RuntimeError, match=match):
            eng.run_points(samples, tf)
        if device == "cuda":  # the old path (voxelize + run) checks the same way
            monkeypatch.setenv("PRIORMOTION_POINTS_GRAPH", "0")
            with pytest.raises(RuntimeError, match=match):
                eng.run_points(samples, tf)
            monkeypatch.delenv("PRIORMOTION_POINTS_GRAPH")
