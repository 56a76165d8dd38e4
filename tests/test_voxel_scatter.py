# SPDX-License-Identifier: Apache-2.0
"""voxel_scatter: native kernel vs the plain PyTorch reference (bit-exact), the official MotionNet
grid, the transform path, awkward points, bad input, voxelize / voxel_indices."""
import os
import subprocess
import sys

import warnings

import numpy as np
import pytest
import torch

from conftest import DEVICES, REPO, shared_file
from priormotion_rt.ops.voxel_scatter import (DEFAULT_EXTENTS, DEFAULT_VOXEL_SIZE, has_kernel,
                                              voxel_indices, voxel_scatter,
                                              voxel_scatter_reference, voxelize)


@pytest.fixture(autouse=True)
def _needs_kernel(request):
    """A device parameter whose kernel is not built yet (CUDA, for now) skips, not fails."""
    device = getattr(request.node, "callspec", None) and request.node.callspec.params.get("device")
    if device and not has_kernel(device):
        pytest.skip(f"no {device} kernel for voxel_scatter in this build")


OUT_DTYPES = [torch.uint8, torch.bool, torch.float32, torch.float16, torch.bfloat16]
LAYOUTS = ["bev", "frames"]
F32 = np.float32


def awkward_rows(seed=0, voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS):
    """(M, 5) float32: per axis, the extents, their float32 neighbours, every voxel boundary k*v (as
    float32) and its neighbours, NaN, +-Inf; the other two coordinates random inside; duplicates."""
    g = np.random.default_rng(seed)
    rows = []
    for a in range(3):
        lo, hi, v = extents[2 * a], extents[2 * a + 1], voxel_size[a]
        ks = np.arange(np.floor(lo / v), np.ceil(hi / v) + 1)
        b = (ks * v).astype(F32)
        vals = np.concatenate([[lo, hi, np.nan, np.inf, -np.inf], b, np.nextafter(b, F32(-np.inf)),
                               np.nextafter(b, F32(np.inf))]).astype(F32)
        for e in (lo, hi):
            vals = np.concatenate([vals, np.nextafter(F32(e), F32([-np.inf, np.inf]))])
        r = np.empty((len(vals), 5), F32)
        for c in range(3):
            lo_c, hi_c = extents[2 * c], extents[2 * c + 1]
            r[:, c] = g.uniform(lo_c + 0.01, hi_c - 0.01, len(vals))
        r[:, a], r[:, 3:] = vals, 7.0
        rows.append(r)
    rows = np.concatenate(rows)
    return np.concatenate([rows, rows[::7]])  # duplicates


def cloud(n, seed, awkward=True):
    """(n (+ awkward rows), 5) float32 points around the default crop, a third snapped to a voxel
    boundary on some axis."""
    g = np.random.default_rng(seed)
    p = np.empty((n, 5), F32)
    p[:, 0], p[:, 1] = g.uniform(-34, 34, n), g.uniform(-34, 34, n)
    p[:, 2], p[:, 3:] = g.uniform(-4, 3, n), g.random((n, 2))
    snap = g.random(n) < 0.3
    axis = g.integers(0, 3, n)
    v = np.asarray(DEFAULT_VOXEL_SIZE)[axis]
    p[snap, axis[snap]] = (np.round(p[snap, axis[snap]] / v[snap]) * v[snap]).astype(F32)
    return np.concatenate([p, awkward_rows(seed)]) if awkward else p


def random_poses(t, seed):
    """(t, 4, 4) float64 rigid poses: any yaw, small roll/pitch, metres of translation."""
    g = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (t, 1, 1))
    for i in range(t):
        yaw, roll, pitch = g.uniform(-np.pi, np.pi), *g.uniform(-0.05, 0.05, 2)
        cz, sz, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll)
        cy, sy = np.cos(pitch), np.sin(pitch)
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        out[i, :3, :3] = rz @ ry @ rx
        out[i, :3, 3] = [*g.uniform(-2, 2, 2), g.uniform(-0.3, 0.3)]
    return out


def apply_pose(p, m):
    """The documented transform: ((R0 x + R1 y) + R2 z) + t in float64 (numpy rounds each
    operation), rounded to float32. Extra columns are kept."""
    x, y, z = (p[:, i].astype(np.float64) for i in range(3))
    out = p.copy()
    for r in range(3):
        out[:, r] = (m[r, 0] * x + m[r, 1] * y + m[r, 2] * z + m[r, 3]).astype(F32)
    return out


def store(a, storage):
    """(N, 5) float32 numpy -> torch (N, C>=3) float32 with the given storage."""
    if storage == "contiguous":
        return torch.from_numpy(np.ascontiguousarray(a[:, :3]))
    if storage == "slice":  # column slice of an (N, 5) array: strides (5, 1)
        return torch.from_numpy(a)[:, :3]
    assert storage == "transposed"  # strides (1, N)
    return torch.from_numpy(np.ascontiguousarray(a.T)).t()


def as_form(sweeps, form, storage, device, seed=0):
    """-> (points list, sweep_index or None) for the list form or the indexed forms."""
    if form == "list":
        return [store(s, storage).to(device) for s in sweeps], None
    t = len(sweeps)
    pts = np.concatenate(sweeps)
    idx = np.concatenate([np.full(len(s), i) for i, s in enumerate(sweeps)])
    if form == "indexed32":  # shuffled, with out-of-range sweeps (dropped by the op)
        g = np.random.default_rng(seed)
        extra = pts[g.integers(0, len(pts), 300)]
        pts = np.concatenate([pts, extra])
        idx = np.concatenate([idx, g.choice([-1, t, 99, -(2 ** 31), 2 ** 31 - 1], 300)])
        perm = g.permutation(len(pts))
        pts, idx = pts[perm], idx[perm].astype(np.int32)
    else:  # "indexed64": sorted by sweep, in range
        idx = idx.astype(np.int64)
    return [store(pts, storage).to(device)], torch.from_numpy(idx).to(device)


SWEEPS = [cloud(3001, 1), cloud(0, 2, awkward=False), cloud(1999, 3)]  # includes an empty sweep


def check_native_vs_reference(device, form, storage, with_tf, dtype, layout):
    points, si = as_form(SWEEPS, form, storage, device)
    tf = torch.from_numpy(random_poses(3, 5)).to(device) if with_tf else None
    args = (points, si, 3, tf, DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS, dtype, layout)
    out = voxel_scatter(*args, backend="native")
    ref = voxel_scatter_reference(*args)
    assert out.dtype == dtype and out.device.type == device
    assert out.shape == ((3, 256, 256, 13) if layout == "bev" else (3, 13, 256, 256))
    assert torch.equal(out, ref)
    assert int(out[0].count_nonzero()) > 1000 and int(out[1].count_nonzero()) == 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("form", ["list", "indexed32", "indexed64"])
@pytest.mark.parametrize("storage", ["contiguous", "slice", "transposed"])
@pytest.mark.parametrize("with_tf", [False, True])
def test_forms_and_strides_match_reference(device, form, storage, with_tf):
    check_native_vs_reference(device, form, storage, with_tf, torch.uint8, "bev")


@pytest.mark.parametrize("device", DEVICES)
def test_many_sweeps_in_one_list(device):
    """40 sweeps in one call (the engines voxelize a batch of 8 samples' 5 sweeps at once; the CUDA
    kernel takes 16 a launch): frame i is sweep i alone, as 8 calls of 5 sweeps give, and as the
    reference says."""
    sweeps = [torch.from_numpy(cloud(400 + 37 * i, seed=i)) for i in range(40)]
    tf = torch.from_numpy(random_poses(40, seed=3))
    pts = [p.to(device) for p in sweeps]
    whole = voxel_scatter(pts, None, 40, tf.to(device), backend="native")
    parts = torch.cat([voxel_scatter(pts[i:i + 5], None, 5, tf[i:i + 5].to(device), backend="native")
                       for i in range(0, 40, 5)])
    assert whole.shape[0] == 40 and torch.equal(whole, parts)
    assert torch.equal(whole.cpu(), voxel_scatter_reference(sweeps, None, 40, tf))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("form", ["list", "indexed32"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", OUT_DTYPES)
def test_dtypes_and_layouts_match_reference(device, form, layout, dtype):
    check_native_vs_reference(device, form, "slice", True, dtype, layout)


def numpy_official(p, voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS):
    """The official approach: float32 array vs Python float crop, np.floor(p / v) in float64.
    NB: Python floats, not np.float64 scalars: under NumPy 2 (NEP 50) the latter would compare in
    float64, which differs from float32 only for extents that float32 cannot represent."""
    e = np.asarray(extents).reshape(3, 2)
    keep = np.ones(len(p), bool)
    for a in range(3):
        keep &= (p[:, a] > float(e[a, 0])) & (p[:, a] < float(e[a, 1]))
    idx = np.floor(p[keep, :3] / np.asarray(voxel_size)).astype(np.int64)
    idx -= np.floor(e[:, 0] / np.asarray(voxel_size)).astype(np.int64)
    dims = (np.ceil(e[:, 1] / voxel_size) - np.floor(e[:, 0] / voxel_size)).astype(int)
    grid = np.zeros(dims, bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


@pytest.mark.parametrize("grid", ["default", "odd"])
def test_awkward_points_match_numpy_official(grid):
    vs, ex = (DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS) if grid == "default" else \
        ((0.3, 0.7, 0.1), (-10.1, 9.7, -5.05, 5.3, -2.2, 1.3))
    p = np.concatenate([awkward_rows(4, vs, ex), cloud(500, 4)])
    out = voxel_scatter([torch.from_numpy(p)], voxel_size=vs, extents=ex, backend="native")
    assert torch.equal(out[0].bool(), torch.from_numpy(numpy_official(p, vs, ex)))


@pytest.mark.parametrize("vs,ex", [
    ((1.0, 0.3, 2.0 ** -6), (-8.0, 8.0, -3.0, 3.0, -0.5, 0.5)),
    ((0.7, 4.0, 0.5), (-7.0, 7.1, -40.0, 40.0, -3.0, 2.0)),
    ((2.0 ** -12, 2.0 ** 9, 0.4), (-0.01, 0.01, -5000.0, 5000.0, -3.0, 2.0)),
])
def test_power_of_two_voxels_match_numpy_official(vs, ex):
    """A power-of-two voxel size bins with an exact reciprocal multiply on the CPU (voxel_binning.h:
    Params::inv); other axes divide. Boundaries and their float32 neighbours on every axis, on the
    AVX2 path (and its scalar tail)."""
    p = np.concatenate([awkward_rows(5, vs, ex), cloud(300, 5)])
    out = voxel_scatter([torch.from_numpy(p)], voxel_size=vs, extents=ex, backend="native")
    assert torch.equal(out[0].bool(), torch.from_numpy(numpy_official(p, vs, ex)))
    ref = voxel_scatter_reference([torch.from_numpy(p)], voxel_size=vs, extents=ex)
    assert torch.equal(out, ref)


def test_boundary_cells():
    nx = lambda a, b: float(np.nextafter(F32(a), F32(b)))  # noqa: E731
    pts = torch.tensor([[nx(-32, 0), 0.0, 0.0], [nx(32, 0), 0.0, 0.0], [0.25, 0.0, nx(2, 0)],
                        [-0.25, 0.0, nx(-3, 0)], [float(F32(0.4)), 0.0, float(F32(0.4))],
                        [0.0, 0.0, nx(float(F32(0.4)), 0)],
                        [-32.0, 0.0, 0.0], [32.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, -3.0],
                        [nx(32, 99), 0.0, 0.0], [0.0, float("nan"), 0.0], [0.0, float("inf"), 0.0],
                        [float("-inf"), 0.0, 0.0], [0.0, 0.0, float("inf")]], dtype=torch.float32)
    out = voxel_scatter([pts], backend="native")
    got = sorted(map(tuple, voxel_indices(out)[0].tolist()))
    # x: floor(p / 0.25) + 128; z: floor(p / 0.4) + 8 (0.4f is just above 0.4 -> 1; below it -> 0).
    assert got == sorted([(0, 128, 8), (255, 128, 8), (129, 128, 12), (127, 128, 0), (129, 128, 9),
                          (128, 128, 8)])


@pytest.mark.parametrize("with_tf", [False, True])
def test_nan_inf_dropped(with_tf):
    bad = [float("nan"), float("inf"), float("-inf")]
    pts = torch.tensor([[b if c == a else 1.0 for c in range(3)] for a in range(3) for b in bad])
    tf = torch.eye(4, dtype=torch.float64)[None] if with_tf else None
    assert voxel_scatter([pts], transforms=tf, backend="native").count_nonzero() == 0
    assert voxel_scatter_reference([pts], transforms=tf).count_nonzero() == 0


def test_duplicates_empty_and_one_point():
    one = torch.tensor([[1.0, 2.0, 0.5]])
    a = voxel_scatter([one], backend="native")
    assert int(a.sum()) == 1 and a[0, 132, 136, 9] == 1
    assert torch.equal(voxel_scatter([one.expand(10000, 3)], backend="native"), a)  # stride 0 rows
    for dtype in OUT_DTYPES:
        z = voxel_scatter([torch.zeros(0, 3)] * 4, dtype=dtype, layout="frames", backend="native")
        assert z.shape == (4, 13, 256, 256) and z.dtype == dtype and z.count_nonzero() == 0
    z = voxel_scatter([torch.zeros(0, 4)], torch.zeros(0, dtype=torch.int32), 2, backend="native")
    assert z.shape == (2, 256, 256, 13) and z.count_nonzero() == 0


def test_scalar_path_matches_reference():
    """The non-AVX2 path (ATEN_CPU_CAPABILITY=default) in a fresh process; AVX2 tails use it too."""
    code = f"""
import sys, torch; sys.path.insert(0, {str(REPO / 'tests')!r})
assert torch.backends.cpu.get_cpu_capability() == "DEFAULT"
from test_voxel_scatter import *
for form in ("list", "indexed32", "indexed64"):
    for with_tf in (False, True):
        for dtype, layout in ((torch.uint8, "bev"), (torch.float16, "frames")):
            points, si = as_form(SWEEPS, form, "slice", "cpu")
            tf = torch.from_numpy(random_poses(3, 6)) if with_tf else None
            args = (points, si, 3, tf, DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS, dtype, layout)
            out = voxel_scatter(*args, backend="native")
            assert torch.equal(out, voxel_scatter_reference(*args)), (form, with_tf, dtype)
print("ok")
"""
    env = dict(os.environ, ATEN_CPU_CAPABILITY="default")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       cwd=REPO)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_conformance_grid(conformance_sweeps):
    import priormotion_rt as pm
    sweeps, bev = conformance_sweeps
    out = pm.voxelize(sweeps)
    assert out.shape == (5, 256, 256, 13) and out.dtype == torch.uint8
    assert torch.equal(out.bool(), torch.from_numpy(bev))
    frames = pm.voxelize(sweeps, layout="frames", dtype=torch.float16)
    assert torch.equal(frames, torch.from_numpy(bev).permute(0, 3, 1, 2).half())
    assert torch.equal(voxelize(sweeps, backend="reference"), out)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("form", ["list", "indexed32", "indexed64"])
def test_transform_equals_pretransformed(device, form):
    poses = random_poses(3, 11)
    pre = [apply_pose(s, m) for s, m in zip(SWEEPS, poses)]
    points, si = as_form(SWEEPS, form, "slice", device, seed=3)
    points_pre, si_pre = as_form(pre, form, "slice", device, seed=3)  # same order and indices
    tf = torch.from_numpy(poses).to(device)
    a = voxel_scatter(points, si, 3, tf, backend="native")
    assert torch.equal(a, voxel_scatter(points_pre, si_pre, 3, backend="native"))
    assert torch.equal(a, voxel_scatter_reference(points, si, 3, tf))
    eye = torch.eye(4, dtype=torch.float64, device=device).repeat(3, 1, 1)
    assert torch.equal(voxel_scatter(points, si, 3, eye, backend="native"),
                       voxel_scatter(points, si, 3, backend="native"))


def test_argoverse2_ego_motion():
    """Sweep 0 compensated into sweep 1's frame with the published ego motion (z shifted -1.5 m to
    the nuScenes crop) equals voxelizing the pre-transformed points, and overlaps sweep 1 better."""
    d = np.load(shared_file("data/argoverse2/av2_7fab2350_2sweeps.npz"))
    shift = np.eye(4)
    shift[2, 3] = -1.5
    poses = np.stack([shift @ d["ego_motion_ego_motion"][0].astype(np.float64), shift])
    sweeps = [d["points_0"], d["points_1"]]
    out = voxelize(sweeps, poses)
    assert torch.equal(out, voxelize([apply_pose(s, m) for s, m in zip(sweeps, poses)]))
    assert torch.equal(out, voxelize(sweeps, poses, backend="reference"))
    raw = voxelize(sweeps, np.stack([shift, shift])).bool()
    iou = lambda a, b: float((a & b).sum() / (a | b).sum())  # noqa: E731
    g = out.bool()
    assert g[0].sum() > 10000 and iou(g[0], g[1]) > iou(raw[0], raw[1]) + 0.1


SMALL = ([0.5, 0.5, 0.5], [-4.0, 4.0, -4.0, 4.0, -2.0, 2.0])


def test_opcheck():
    g = torch.Generator().manual_seed(0)
    p = [torch.randn(200, 5, generator=g) * 3 for _ in range(3)]
    si32 = torch.randint(-1, 4, (200,), generator=g, dtype=torch.int32)
    tf = torch.from_numpy(random_poses(3, 1))
    samples = [([p[0], p[1], p[2]], None, 3, None, *SMALL, torch.uint8, "bev"),
               ([p[0][:, :3], p[1].t().contiguous().t(), p[2]], None, 3, tf, *SMALL, torch.float32,
                "frames"),
               ([p[0]], si32, 3, None, *SMALL, torch.bool, "frames"),
               ([p[1]], si32.long(), 3, tf, *SMALL, torch.float16, "bev"),
               ([p[2][:0]], si32[:0], 2, None, *SMALL, torch.bfloat16, "bev")]
    for args in samples:
        torch.library.opcheck(torch.ops.priormotion.voxel_scatter.default, args)


def op_args(**kw):
    p = [torch.zeros(5, 3)] * 3
    base = dict(points=p, sweep_index=None, num_sweeps=3, transforms=None,
                voxel_size=list(DEFAULT_VOXEL_SIZE), extents=list(DEFAULT_EXTENTS),
                dtype=torch.uint8, layout="bev")
    base.update(kw)
    return list(base.values())


BAD = [
    (dict(points=[torch.zeros(5, 3)] * 2 + [torch.zeros(12, 2, dtype=torch.half)]),
     r"points\[2\] must be \(N, >=3\) float32, got \[12, 2\] Half on cpu"),
    (dict(points=[torch.zeros(5, 3, dtype=torch.float64)] * 3), r"points\[0\] must be .*Double"),
    (dict(points=[torch.zeros(5)] * 3), r"points\[0\] must be \(N, >=3\) float32, got \[5\]"),
    (dict(num_sweeps=0), "num_sweeps must be >= 1, got 0"),
    (dict(num_sweeps=4), "points must hold num_sweeps = 4 tensors .* got 3"),
    (dict(sweep_index=torch.zeros(5, dtype=torch.int32)), "exactly one .* got 3 tensors"),
    (dict(points=[torch.zeros(5, 3)], sweep_index=torch.zeros(6, dtype=torch.int32)),
     r"sweep_index must be \(N,\) = \(5,\) int32 or int64, got \[6\]"),
    (dict(points=[torch.zeros(5, 3)], sweep_index=torch.zeros(5)), "sweep_index must be .* Float"),
    (dict(points=[torch.zeros(5, 3)], sweep_index=torch.zeros(5, 1, dtype=torch.long)),
     r"sweep_index must be .*\[5, 1\]"),
    (dict(transforms=torch.zeros(3, 3, 4, dtype=torch.float64)),
     r"transforms must be \(num_sweeps, 4, 4\) = \(3, 4, 4\) float64, got \[3, 3, 4\]"),
    (dict(transforms=torch.zeros(3, 4, 4)), "transforms must be .* Float"),
    (dict(transforms=torch.zeros(2, 4, 4, dtype=torch.float64)), r"transforms .*got \[2, 4, 4\]"),
    (dict(voxel_size=[0.25, 0.25]), "voxel_size must have 3 values"),
    (dict(voxel_size=[0.25, 0.0, 0.4]), "voxel_size must be finite and > 0"),
    (dict(voxel_size=[0.25, float("nan"), 0.4]), "voxel_size must be finite and > 0"),
    (dict(extents=[-32.0, 32.0, -32.0, 32.0, -3.0]), "extents must have 6 values"),
    (dict(extents=[-32.0, 32.0, 5.0, 5.0, -3.0, 2.0]), r"min < max, got y range \[5, 5\]"),
    (dict(extents=[-32.0, float("inf"), -32.0, 32.0, -3.0, 2.0]), "extents must be finite"),
    (dict(voxel_size=[1e-3, 1e-3, 1e-3]), "at most 2147483648 cells per sweep, got 64000 x 64000"),
    (dict(extents=[-1e7, 1e7, -32.0, 32.0, -3.0, 2.0], voxel_size=[1e-3, 1.0, 1.0]),
     "1 to 2147483648 cells per sweep, got 2e\\+10 along x"),
    (dict(dtype=torch.int32), "dtype must be uint8, bool, float32, float16 or bfloat16, got Int"),
    (dict(layout="xyz"), 'layout must be "bev" .* or "frames" .*, got "xyz"'),
]


@pytest.mark.parametrize("kw,match", BAD, ids=[m[:30] for _, m in BAD])
def test_bad_inputs(kw, match):
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.voxel_scatter(*op_args(**kw))


@pytest.mark.cuda
def test_device_mismatch():
    if not has_kernel("cuda"):
        pytest.skip("no cuda kernel for voxel_scatter in this build")
    p = torch.zeros(5, 3, device="cuda")
    with pytest.raises(RuntimeError, match=r"sweep_index must be on cuda:0 like points"):
        torch.ops.priormotion.voxel_scatter(*op_args(points=[p], sweep_index=torch.zeros(
            5, dtype=torch.int32)))
    with pytest.raises(RuntimeError, match=r"points\[1\] must be on cuda:0"):
        torch.ops.priormotion.voxel_scatter(*op_args(points=[p, p.cpu(), p]))


GOOD = [np.zeros((4, 3), F32)] * 2
NON_AFFINE = np.tile(np.eye(4), (2, 1, 1))
NON_AFFINE[1, 3, 0] = 0.5
PY_BAD = [  # (exception, message, call)
    (TypeError, r"sweeps\[1\] must be a numpy array or torch tensor, got list",
     lambda: voxelize([GOOD[0], [[0.0, 0.0, 0.0]]])),
    (TypeError, "sweeps must be a list", lambda: voxelize("points.bin")),
    (ValueError, r"sweeps\[0\] must be \(N, >=3\)", lambda: voxelize([np.zeros((4, 2), F32)])),
    (TypeError, r"sweeps\[0\] must be float32, float64, float16",
     lambda: voxelize([np.zeros((4, 3), int)])),
    (ValueError, "at least one .* empty list", lambda: voxelize([])),
    (ValueError, "at least one .* empty list", lambda: voxel_scatter([])),
    (ValueError, r"transforms\[1\] must be affine", lambda: voxelize(GOOD, NON_AFFINE)),
    (ValueError, r"transforms\[1\] must be affine \(bottom row \[0, 0, 0, 1\]\), got \[0.5,",
     lambda: voxel_scatter([torch.from_numpy(g) for g in GOOD],
                           transforms=torch.from_numpy(NON_AFFINE))),
    (ValueError, r"transforms must be \(T, 4, 4\) with T = 2",
     lambda: voxelize(GOOD, np.eye(4)[None])),
    (ValueError, r"transforms must be \(T, 4, 4\), got shape \(4, 4\)",
     lambda: voxelize(GOOD, np.eye(4))),
    (TypeError, "transforms must be a float array",
     lambda: voxelize(GOOD, np.zeros((2, 4, 4), int))),
    (ValueError, "transforms must be finite", lambda: voxelize(GOOD, NON_AFFINE * np.nan)),
    (ValueError, "num_sweeps is required", lambda: voxelize(GOOD[0], sweep_index=np.zeros(4, int))),
    (ValueError, "num_sweeps is required",
     lambda: voxel_scatter(torch.zeros(4, 3), torch.zeros(4, dtype=torch.long))),
    (TypeError, "sweep_index must be an integer array",
     lambda: voxelize(GOOD[0], sweep_index=np.zeros(4), num_sweeps=1)),
    (ValueError, r"sweep_index must be \(N,\) = \(4,\)",
     lambda: voxelize(GOOD[0], sweep_index=np.zeros(3, int), num_sweeps=1)),
    (ValueError, "with sweep_index, sweeps must be one", lambda: voxelize(GOOD, sweep_index=[0])),
    (ValueError, "voxel_size must be finite", lambda: voxelize(GOOD, voxel_size=(0.25, -1, 0.4))),
    (ValueError, "extents must have min < max",
     lambda: voxelize(GOOD, extents=(1, 0, -32, 32, -3, 2))),
    (TypeError, "dtype must be one of", lambda: voxelize(GOOD, dtype=torch.int64)),
    (ValueError, "layout must be", lambda: voxelize(GOOD, layout="xyz")),
    (TypeError, "grid must be a torch tensor", lambda: voxel_indices(np.zeros((1, 2, 2, 2)))),
    (ValueError, r"grid must be a 'bev' grid \(T, X, Y, Z\)",
     lambda: voxel_indices(torch.zeros(3, 3))),
]


@pytest.mark.parametrize("exc,match,fn", PY_BAD, ids=[m[:30] for _, m, _ in PY_BAD])
def test_python_api_errors(exc, match, fn):
    with pytest.raises(exc, match=match):
        fn()


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_out_of_range_sweep_index(dtype):
    p = cloud(2000, 8, awkward=False)
    idx = np.random.default_rng(0).integers(0, 3, len(p))
    bad = np.random.default_rng(1).random(len(p)) < 0.2
    lim = torch.iinfo(dtype)
    idx[bad] = np.random.default_rng(2).choice([-1, 3, 7, lim.min, lim.max], bad.sum())
    si = torch.from_numpy(idx).to(dtype)
    out = voxel_scatter([torch.from_numpy(p)], si, 3, backend="native")
    valid = [torch.from_numpy(p[idx == t]) for t in range(3)]
    assert torch.equal(out, voxel_scatter(valid, backend="native")) and out.count_nonzero() > 0
    with pytest.raises(ValueError, match=r"sweep_index must lie in \[0, num_sweeps=3\)"):
        voxelize(p, sweep_index=si, num_sweeps=3)
    assert torch.equal(voxelize(p, sweep_index=si, num_sweeps=3, check=False), out)


def test_voxelize_input_conversion():
    p = cloud(3000, 9)
    ref = voxelize([p])
    assert torch.equal(voxelize(p), ref)  # a single array without sweep_index is one sweep
    p64 = p.astype(np.float64) + 1e-9  # float64: rounded to nearest float32 (numpy astype)
    assert torch.equal(voxelize([p64]), voxelize([p64.astype(F32)]))
    assert torch.equal(voxelize([torch.from_numpy(p64)]), voxelize([p64.astype(F32)]))
    p16 = p.astype(np.float16)  # float16 widens exactly
    assert torch.equal(voxelize([p16]), voxelize([p16.astype(F32)]))
    assert torch.equal(voxelize([p[::-1]]), ref)  # negative strides, read-only arrays
    ro = p.copy()
    ro.flags.writeable = False
    with warnings.catch_warnings():  # torch's read-only warning is ours to silence
        warnings.simplefilter("error")
        assert torch.equal(voxelize([ro]), ref)
    assert torch.equal(voxelize([p.astype(">f4")]), ref)
    tf = np.eye(4, dtype=np.float32)[None]  # any float dtype -> float64
    assert torch.equal(voxelize([p], tf), ref)


def test_voxel_indices_round_trip_and_order(conformance_sweeps):
    sweeps, bev = conformance_sweeps
    grid = voxelize(sweeps)
    ind = voxel_indices(grid)
    assert len(ind) == 5
    for t, (i, s) in enumerate(zip(ind, sweeps)):
        assert i.dtype == torch.int32 and i.shape[1] == 3
        # The official generator: unique floor indices, sorted lexicographically (x, y, z).
        e = np.asarray(DEFAULT_EXTENTS).reshape(3, 2)
        keep = np.all((s[:, :3] > e[:, 0]) & (s[:, :3] < e[:, 1]), axis=1)
        official = np.unique(np.floor(s[keep, :3] / np.asarray(DEFAULT_VOXEL_SIZE)).astype(np.int32)
                             + np.array([128, 128, 8], np.int32), axis=0)
        assert np.array_equal(i.numpy(), official)
        back = torch.zeros(256, 256, 13, dtype=torch.uint8)
        back[i[:, 0].long(), i[:, 1].long(), i[:, 2].long()] = 1
        assert torch.equal(back, grid[t])


def test_few_million_points_and_threads():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(3_000_000, 4, generator=g) * torch.tensor([70.0, 70.0, 6.0, 1.0]) - \
        torch.tensor([35.0, 35.0, 3.5, 0.0])
    si = torch.randint(0, 5, (p.shape[0],), generator=g)
    out = voxel_scatter([p], si, 5, backend="native")
    assert torch.equal(out, voxel_scatter_reference([p], si, 5))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert torch.equal(voxel_scatter([p], si, 5, backend="native"), out)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_ten_million_points_and_int64_offsets():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(10_000_000, 3, generator=g) * 70 - 35
    p[:, 2] = p[:, 2] / 10
    assert torch.equal(voxel_scatter([p[:5_000_000], p[5_000_000:]], backend="native"),
                       voxel_scatter_reference([p[:5_000_000], p[5_000_000:]]))
    # 2 sweeps of 2^30 cells: sweep 1's offsets pass 2^31.
    vs, ex = [1.0, 1.0, 1.0], [0.0, 1024.0, 0.0, 1024.0, 0.0, 1024.0]
    q = torch.tensor([[1023.5, 1023.5, 1023.5], [0.5, 0.5, 0.5]])
    out = voxel_scatter([q, q], voxel_size=vs, extents=ex, backend="native")
    assert int(out.count_nonzero()) == 4 and out[1, 1023, 1023, 1023] == 1 and out[1, 0, 0, 0] == 1


def test_exports_with_torch_export():
    """voxel_scatter traces under torch.export: its output shape is static (from the grid args)."""
    class Vox(torch.nn.Module):
        def forward(self, a, b):
            return torch.ops.priormotion.voxel_scatter(
                [a, b], None, 2, None, [0.25, 0.25, 0.4], [-32.0, 32.0, -32.0, 32.0, -3.0, 2.0],
                torch.float16, "frames")

    g = torch.Generator().manual_seed(0)
    a, b = (torch.rand(100, 4, generator=g) * 60 - 30, torch.rand(50, 3, generator=g) * 60 - 30)
    ep = torch.export.export(Vox(), (a, b))
    out = ep.module()(a, b)
    assert out.shape == (2, 13, 256, 256)
    assert torch.equal(out, Vox()(a, b))
