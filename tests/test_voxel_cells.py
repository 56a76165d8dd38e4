# SPDX-License-Identifier: Apache-2.0
"""voxel_cells: native kernel vs the plain PyTorch reference (bit-exact) over the forms, strides,
transforms, layouts and index dtypes; the defining invariant against voxel_scatter; the per-point
rules (order, -1 for dropped points, empty clouds, int32 limit); bad input; opcheck."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import DEVICES, REPO
from priormotion_rt import _native
from priormotion_rt.ops.voxel_cells import (cell_strides, has_kernel, voxel_cells,
                                            voxel_cells_reference)
from priormotion_rt.ops.voxel_scatter import (DEFAULT_EXTENTS, DEFAULT_VOXEL_SIZE, output_shape,
                                              voxel_scatter)
from priormotion_rt.ops.voxel_scatter import has_kernel as scatter_has_kernel
from test_voxel_scatter import (BAD, SMALL, SWEEPS, apply_pose, as_form, awkward_rows, cloud,
                                random_poses)
from test_voxel_scatter import op_args as scatter_op_args

REGISTERED = hasattr(torch.ops.priormotion, "voxel_cells")
IDX_DTYPES = [torch.int32, torch.int64]
LAYOUTS = ["bev", "frames"]
BACKENDS = ["native", "reference"]
CELLS = 256 * 256 * 13
F32 = np.float32


def _skip_native(device):
    if not REGISTERED:
        pytest.skip("priormotion::voxel_cells is not registered in this build (C++ side not built)")
    if not has_kernel(device):
        pytest.skip(f"no {device} kernel for voxel_cells in this build")


@pytest.fixture(autouse=True)
def _needs_kernel(request):
    """A device parameter whose kernel is not built skips, not fails; so does backend="native"
    before the C++ op exists. voxel_scatter (the invariant's other side) must exist there too."""
    params = request.node.callspec.params if hasattr(request.node, "callspec") else {}
    device = params.get("device", "cpu")
    if "device" in params and not scatter_has_kernel(device):
        pytest.skip(f"no {device} kernel for voxel_scatter in this build")
    if ("device" in params and params.get("backend", "native") == "native") \
            or params.get("backend") == "native":
        _skip_native(device)


@pytest.fixture
def native():
    _skip_native("cpu")


def cells(points, si=None, t=None, tf=None, vs=DEFAULT_VOXEL_SIZE, ex=DEFAULT_EXTENTS,
          dtype=torch.int64, layout="bev", backend="native"):
    if backend == "reference":
        return voxel_cells_reference(points, si, t, tf, vs, ex, dtype, layout)
    return voxel_cells(points, si, t, tf, vs, ex, dtype, layout, backend="native")


def grid_of(c, shape):
    """The invariant's grid: 1 at every offset c >= 0 of a flat uint8 grid of `shape`."""
    g = torch.zeros(math.prod(shape), dtype=torch.uint8, device=c.device)
    g[c[c >= 0].long()] = 1
    return g.view(shape)


def n_total(points, si):
    return points[0].shape[0] if si is not None else sum(p.shape[0] for p in points)


def check_native_vs_reference(device, form, storage, with_tf, dtype, layout):
    points, si = as_form(SWEEPS, form, storage, device)
    tf = torch.from_numpy(random_poses(3, 5)).to(device) if with_tf else None
    args = (points, si, 3, tf, DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS, dtype, layout)
    out = voxel_cells(*args, backend="native")
    ref = voxel_cells_reference(*args)
    assert out.dtype == dtype and out.device.type == device and out.dim() == 1
    assert out.shape == (n_total(points, si),)
    assert torch.equal(out, ref)
    kept = out[out >= 0]
    assert kept.numel() > 2000 and int(kept.max()) < 3 * CELLS and bool((out >= -1).all())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("form", ["list", "indexed32", "indexed64"])
@pytest.mark.parametrize("storage", ["contiguous", "slice", "transposed"])
@pytest.mark.parametrize("with_tf", [False, True])
def test_forms_and_strides_match_reference(device, form, storage, with_tf):
    check_native_vs_reference(device, form, storage, with_tf, torch.int64, "bev")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("form", ["list", "indexed32"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", IDX_DTYPES)
def test_dtypes_and_layouts_match_reference(device, form, layout, dtype):
    check_native_vs_reference(device, form, "slice", True, dtype, layout)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("form", ["list", "indexed32", "indexed64"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", IDX_DTYPES)
def test_invariant_against_voxel_scatter(device, backend, form, layout, dtype):
    """The defining invariant, on clouds with the awkward rows (boundaries, NaN/Inf, duplicates),
    an empty sweep and (indexed32) out-of-range sweep indices."""
    points, si = as_form(SWEEPS, form, "slice", device, seed=2)
    tf = torch.from_numpy(random_poses(3, 7)).to(device) if form != "indexed64" else None
    c = cells(points, si, 3, tf, dtype=dtype, layout=layout, backend=backend)
    grid = voxel_scatter(points, si, 3, tf, dtype=torch.uint8, layout=layout, backend="native")
    assert c.dtype == dtype and c.shape == (n_total(points, si),)
    assert torch.equal(grid_of(c, output_shape(3, layout=layout)), grid)
    assert int((c == -1).sum()) > 100  # the crop, NaN/Inf rows (and bad sweeps) really are there


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_order_and_sweep_offsets(backend, layout):
    """List form: all rows of points[0], then points[1], ...; sweep t's offsets are one sweep's
    plus t * cells; the indexed form in sweep order gives the same; a shuffle permutes it."""
    points, _ = as_form(SWEEPS, "list", "slice", "cpu")
    tf = torch.from_numpy(random_poses(3, 9))
    c = cells(points, None, 3, tf, layout=layout, backend=backend)
    parts = []
    for t, p in enumerate(points):
        one = cells([p], None, 1, tf[t:t + 1], layout=layout, backend=backend)
        parts.append(torch.where(one >= 0, one + t * CELLS, -1))
    assert torch.equal(c, torch.cat(parts))
    pts, si = as_form(SWEEPS, "indexed64", "slice", "cpu")
    assert torch.equal(cells(pts, si, 3, tf, layout=layout, backend=backend), c)
    perm = torch.from_numpy(np.random.default_rng(0).permutation(len(si)))
    shuffled = cells([pts[0][perm]], si[perm].int(), 3, tf, dtype=torch.int32, layout=layout,
                     backend=backend)
    assert torch.equal(shuffled, c[perm].int())


def numpy_cells(p, t, poses, num_sweeps, vs, ex, layout):
    """An independent per-point oracle: the documented pose ((R0 x + R1 y) + R2 z) + t in float64
    rounded to float32, the float32 crop against Python floats (numpy, as the official code),
    np.floor(p / v) - floor(min / v) in float64, the layout's strides."""
    q = p.copy()
    if poses is not None:
        for s in range(num_sweeps):
            q[t == s] = apply_pose(p[t == s], poses[s])
    e = np.asarray(ex, np.float64).reshape(3, 2)
    keep = (t >= 0) & (t < num_sweeps)
    for a in range(3):
        keep &= (q[:, a] > float(e[a, 0])) & (q[:, a] < float(e[a, 1]))
    with np.errstate(invalid="ignore"):
        idx = np.floor(q[:, :3].astype(np.float64) / np.asarray(vs)) - np.floor(e[:, 0] / vs)
    dims = (np.ceil(e[:, 1] / vs) - np.floor(e[:, 0] / vs)).astype(np.int64)
    keep &= np.all((idx >= 0) & (idx < dims), axis=1)
    idx = np.where(keep[:, None], idx, 0).astype(np.int64)
    dx, dy, dz = dims
    sx, sy, sz = (dy * dz, dz, 1) if layout == "bev" else (dy, 1, dx * dy)
    off = t * (dx * dy * dz) + idx[:, 0] * sx + idx[:, 1] * sy + idx[:, 2] * sz
    return np.where(keep, off, -1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("grid", ["default", "odd"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("with_tf", [False, True])
def test_per_point_against_numpy(backend, grid, layout, with_tf):
    vs, ex = (DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS) if grid == "default" else \
        ((0.3, 0.7, 0.1), (-10.1, 9.7, -5.05, 5.3, -2.2, 1.3))
    p = np.concatenate([awkward_rows(4, vs, ex), cloud(1500, 4)])
    t = np.random.default_rng(5).choice([0, 1, 2, -1, 3], len(p), p=[0.3, 0.3, 0.3, 0.05, 0.05])
    poses = random_poses(3, 4) if with_tf else None
    want = numpy_cells(p, t, poses, 3, vs, ex, layout)
    tf = torch.from_numpy(poses) if with_tf else None
    got = cells([torch.from_numpy(p)], torch.from_numpy(t), 3, tf, vs, ex, layout=layout,
                backend=backend)
    assert np.array_equal(got.numpy(), want) and (want >= 0).sum() > 300


@pytest.mark.parametrize("backend", BACKENDS)
def test_known_cells(backend):
    one = torch.tensor([[1.0, 2.0, 0.5]])  # x 4 + 128, y 8 + 128, z floor(0.5 / 0.4) + 8
    bev, frames = 132 * 256 * 13 + 136 * 13 + 9, 9 * 256 * 256 + 132 * 256 + 136
    assert cells([one], backend=backend).tolist() == [bev]
    assert cells([one], layout="frames", backend=backend).tolist() == [frames]
    c = cells([one, one.expand(5, 3)], dtype=torch.int32, backend=backend)  # stride-0 rows
    assert c.dtype == torch.int32 and c.tolist() == [bev] + [CELLS + bev] * 5
    assert cell_strides(layout="bev") == (CELLS, 256 * 13, 13, 1)
    assert cell_strides(layout="frames") == (CELLS, 256, 1, 256 * 256)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("with_tf", [False, True])
def test_nan_inf_give_minus_one(backend, with_tf):
    bad = [float("nan"), float("inf"), float("-inf")]
    pts = torch.tensor([[b if c == a else 1.0 for c in range(3)] for a in range(3) for b in bad]
                       + [[1.0, 2.0, 0.5]])
    tf = torch.eye(4, dtype=torch.float64)[None] if with_tf else None
    c = cells([pts], tf=tf, backend=backend)
    assert c.tolist() == [-1] * 9 + [132 * 256 * 13 + 136 * 13 + 9]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", IDX_DTYPES)
def test_empty_clouds(device, backend, dtype):
    z = cells([torch.zeros(0, 3, device=device)], dtype=dtype, backend=backend)
    assert z.shape == (0,) and z.dtype == dtype and z.device.type == device
    z = cells([torch.zeros(0, 4, device=device)], torch.zeros(0, dtype=torch.int32, device=device),
              2, dtype=dtype, layout="frames", backend=backend)
    assert z.shape == (0,) and z.dtype == dtype
    z = cells([torch.zeros(0, 3, device=device)] * 4, dtype=dtype, backend=backend)
    assert z.shape == (0,) and z.dtype == dtype
    # some empty sweeps in a list: the others keep their sweep's offsets
    a, b = (torch.from_numpy(cloud(700, s)).to(device) for s in (1, 2))
    e = torch.zeros(0, 3, device=device)
    pts = [e, a, e, e, b[:, :3], e]
    c = cells(pts, dtype=dtype, backend=backend)
    assert c.shape == (a.shape[0] + b.shape[0],)
    ca, cb = (cells([p], dtype=dtype, backend=backend) for p in (a, b))
    shift = lambda x, t: torch.where(x >= 0, x + t * CELLS, -1).to(dtype)  # noqa: E731
    assert torch.equal(c, torch.cat([shift(ca, 1), shift(cb, 4)]))
    assert torch.equal(grid_of(c, output_shape(6)),
                       voxel_scatter(pts, dtype=torch.uint8, backend="native"))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_out_of_range_sweep_index(backend, dtype):
    p = torch.from_numpy(cloud(2000, 8, awkward=False))
    idx = np.random.default_rng(0).integers(0, 3, len(p))
    bad = np.random.default_rng(1).random(len(p)) < 0.2
    lim = torch.iinfo(dtype)
    idx[bad] = np.random.default_rng(2).choice([-1, 3, 7, lim.min, lim.max], bad.sum())
    si, badt = torch.from_numpy(idx).to(dtype), torch.from_numpy(bad)
    c = cells([p], si, 3, backend=backend)
    assert bool((c[badt] == -1).all()) and int((c[~badt] >= 0).sum()) > 1000
    assert torch.equal(c[~badt], cells([p[~badt]], si[~badt], 3, backend=backend))
    tf = torch.from_numpy(random_poses(3, 2))  # the pose lookup never reads a bad sweep's row
    c = cells([p], si, 3, tf, backend=backend)
    assert bool((c[badt] == -1).all())
    assert torch.equal(c[~badt], cells([p[~badt]], si[~badt], 3, tf, backend=backend))


@pytest.mark.parametrize("device", DEVICES)
def test_many_sweeps_in_one_list(device):
    """40 sweeps in one call (the CUDA kernel takes 16 a launch): the reference's offsets, and 8
    calls of 5 sweeps shifted by their first sweep's offset."""
    sweeps = [torch.from_numpy(cloud(300 + 37 * i, seed=i)) for i in range(40)]
    sweeps[7] = sweeps[7][:0]  # an empty one, and one at a launch boundary
    sweeps[16] = sweeps[16][:0]
    tf = torch.from_numpy(random_poses(40, seed=3))
    pts = [p.to(device) for p in sweeps]
    whole = voxel_cells(pts, None, 40, tf.to(device), dtype=torch.int32, backend="native")
    parts = []
    for i in range(0, 40, 5):
        c = voxel_cells(pts[i:i + 5], None, 5, tf[i:i + 5].to(device), backend="native")
        parts.append(torch.where(c >= 0, c + i * CELLS, -1))
    assert torch.equal(whole.long(), torch.cat(parts))
    assert torch.equal(whole.cpu(), voxel_cells_reference(sweeps, None, 40, tf, dtype=torch.int32))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_strided_sweep_index(device, backend):
    """sweep_index as a column of an (N, 2) tensor (stride 2), int32 and int64."""
    points, si = as_form(SWEEPS, "indexed32", "slice", device)
    for dt in (torch.int32, torch.int64):
        wide = torch.stack([si.to(dt), torch.full_like(si, 99, dtype=dt)], dim=1)
        strided = wide[:, 0]
        assert strided.stride() == (2,)
        assert torch.equal(cells(points, strided, 3, layout="frames", backend=backend),
                           cells(points, strided.contiguous(), 3, layout="frames",
                                 backend="reference"))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("form", ["list", "indexed32", "indexed64"])
def test_transform_equals_pretransformed(device, backend, form):
    poses = random_poses(3, 11)
    pre = [apply_pose(s, m) for s, m in zip(SWEEPS, poses)]
    points, si = as_form(SWEEPS, form, "slice", device, seed=3)
    points_pre, si_pre = as_form(pre, form, "slice", device, seed=3)  # same order and indices
    tf = torch.from_numpy(poses).to(device)
    a = cells(points, si, 3, tf, backend=backend)
    assert torch.equal(a, cells(points_pre, si_pre, 3, backend=backend))
    eye = torch.eye(4, dtype=torch.float64, device=device).repeat(3, 1, 1)
    assert torch.equal(cells(points, si, 3, eye, backend=backend),
                       cells(points, si, 3, backend=backend))


@pytest.mark.parametrize("columns", [5, 3])
def test_non_exact_reciprocals_at_every_boundary(native, columns):
    """Where 1 / v is not exact (here every axis) the kernels divide: at every float32 voxel
    boundary and its neighbours (rows of 5 and of 3 floats) they equal the reference, and a
    reciprocal multiply would not (kept points whose p * fl(1 / v) floors to the wrong cell). A
    multiply with a division fallback near integers was tried for the AVX2 path (session 17) and
    was slower: the loop is bound by its instruction count, not by vdivpd (cpu-2core.md)."""
    vs, ex = (0.7, 0.3, 0.4), (-30.1, 29.7, -20.05, 20.3, -5.2, 3.1)
    p = awkward_rows(3, vs, ex)
    p = np.ascontiguousarray(p[:, :columns])
    want = voxel_cells_reference([torch.from_numpy(p)], None, 1, None, vs, ex, torch.int64, "bev")
    x = p[:, :3].astype(np.float64)
    guess_off = np.floor(x * (1.0 / np.array(vs))) != np.floor(x / np.array(vs))
    assert (guess_off.any(axis=1) & (want.numpy() >= 0)).sum() >= 2  # a multiply would fail
    assert torch.equal(cells([torch.from_numpy(p)], None, 1, None, vs, ex), want)


def _specials(n, seed):
    """(n, 5) float32 rows inside the default crop except for -0.0, +-subnormals, +-tiny, NaN, +-Inf
    and the crop's float32 edges on random axes."""
    g = np.random.default_rng(seed)
    p = cloud(n, seed, awkward=False)[:n]
    tiny = np.finfo(F32).smallest_subnormal
    vals = np.array([-0.0, 0.0, tiny, -tiny, 1e-30, -1e-30, np.nan, np.inf, -np.inf], F32)
    rows = g.integers(0, n, n // 2)
    p[rows, g.integers(0, 3, rows.size)] = g.choice(vals, rows.size)
    return p


@pytest.mark.parametrize("columns", [5, 4, 3])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("storage", ["contiguous", "strided"])
@pytest.mark.parametrize("with_tf", [False, True])
def test_int32_list_form_eight_lane_path(native, columns, layout, storage, with_tf):
    """The list form's int32 cells on the default grid take an 8-lane AVX2 path (poses in float64
    as before, then x and y in float32, exact for v = 0.25: voxel_binning.h, bin_rows_avx2_f32xy), with 16-byte
    row loads where rows hold 4+ contiguous floats. Against the reference and the 4-lane float64
    path (int64 offsets, which never take it), bit for bit: every float32 voxel boundary and its
    neighbours on each axis, the crop's edges, -0.0, subnormals, NaN and +-Inf, sweep lengths
    that are not multiples of 8 (the tail), 3-, 4- and 5-float rows and strided columns."""
    sweeps = [np.concatenate([awkward_rows(s), _specials(997 + 13 * s, s)]) for s in range(3)]
    sweeps.append(_specials(8, 9))  # exactly one 8-row step
    sweeps.append(_specials(5, 10))  # tail only
    pts = []
    for q in sweeps:
        t = torch.from_numpy(np.ascontiguousarray(q[:, :columns]))
        if storage == "strided":  # columns 2 apart: not 16-byte rows
            w = torch.zeros(t.shape[0], 2 * columns)
            w[:, ::2] = t
            t = w[:, ::2]
        pts.append(t)
    n = len(pts)
    # Small motions (as ego poses between sweeps), so that most transformed points stay inside.
    tf = None
    if with_tf:
        tf = torch.from_numpy(random_poses(n, 11))
        tf[:, :3, 3] *= 0.1
    want = voxel_cells_reference(pts, None, n, tf, DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS,
                                 torch.int64, layout)
    got32 = cells(pts, None, n, tf, dtype=torch.int32, layout=layout)
    got64 = cells(pts, None, n, tf, dtype=torch.int64, layout=layout)
    assert torch.equal(got64, want)
    assert got32.dtype == torch.int32 and torch.equal(got32.long(), want)
    assert (want >= 0).sum() > 2000 and (want < 0).sum() > 100


SCALAR_CASES = [(form, with_tf, dtype, layout) for form in ("list", "indexed32", "indexed64")
                for with_tf in (False, True)
                for dtype, layout in (("int64", "bev"), ("int32", "frames"))]


def _scalar_case_results():
    """voxel_cells of every SCALAR_CASES entry in this process (run again under
    ATEN_CPU_CAPABILITY=default by test_scalar_path_matches_avx_and_reference)."""
    out = []
    for form, with_tf, dtype, layout in SCALAR_CASES:
        points, si = as_form(SWEEPS, form, "slice", "cpu")
        tf = torch.from_numpy(random_poses(3, 6)) if with_tf else None
        args = (points, si, 3, tf, DEFAULT_VOXEL_SIZE, DEFAULT_EXTENTS, getattr(torch, dtype),
                layout)
        out.append((voxel_cells(*args, backend="native"), voxel_cells_reference(*args)))
    return out


@pytest.mark.parametrize("env", [{"ATEN_CPU_CAPABILITY": "default"},
                                 {"PRIORMOTION_VB_RANGE_CHECKS": "1"}], ids=["scalar", "range_checks"])
def test_scalar_path_matches_avx_and_reference(native, tmp_path, env):
    """The non-AVX2 path (ATEN_CPU_CAPABILITY=default), and the AVX2 path with its index range
    checks kept where the crop implies them (every grid here), in a fresh process equal this
    process's (vectorised) path and the reference."""
    code = f"""
import sys, torch; sys.path.insert(0, {str(REPO / 'tests')!r})
assert {"ATEN_CPU_CAPABILITY" not in env!r} or torch.backends.cpu.get_cpu_capability() == "DEFAULT"
from test_voxel_cells import _scalar_case_results
torch.save([c for c, _ in _scalar_case_results()], {str(tmp_path / 'scalar.pt')!r})
print("ok")
"""
    env = dict(os.environ, **env)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       cwd=REPO)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]
    scalar = torch.load(tmp_path / "scalar.pt")
    here = _scalar_case_results()
    assert len(scalar) == len(here) == len(SCALAR_CASES)
    for case, s, (vec, ref) in zip(SCALAR_CASES, scalar, here):
        assert torch.equal(s, ref), ("scalar path vs reference", case)
        assert torch.equal(vec, ref), ("vector path vs reference", case)


ONE = torch.tensor([[1.0, 2.0, 0.5]] * 3)
ONE_BEV = 132 * 256 * 13 + 136 * 13 + 9


def test_int32_limit(native):
    """int32 holds offsets up to T * cells - 1 <= 2^31 - 1 (2520 sweeps of the default grid), not 2521; int64 holds
    offsets past 2^31."""
    si = torch.tensor([0, 2519, 2520], dtype=torch.int32)  # the last is out of range: -1
    c = voxel_cells([ONE], si, 2520, dtype=torch.int32, backend="native")
    assert c.dtype == torch.int32 and c.tolist() == [ONE_BEV, 2519 * CELLS + ONE_BEV, -1]
    with pytest.raises(RuntimeError, match="int32") as e:
        voxel_cells([ONE], si, 2521, dtype=torch.int32, backend="native")
    assert "int64" in str(e.value)
    with pytest.raises(RuntimeError, match="int32"):
        voxel_cells([ONE], torch.tensor([0, 1, 2599]), 2600, dtype=torch.int32, backend="native")
    c = voxel_cells([ONE], torch.tensor([0, 1, 2599]), 2600, dtype=torch.int64, backend="native")
    assert c.tolist() == [ONE_BEV, CELLS + ONE_BEV, 2599 * CELLS + ONE_BEV]
    assert int(c[2]) > 2 ** 31


def test_int32_limit_exact_boundary(native):
    """num_sweeps * cells = 2^31 exactly (2 sweeps of 2^30 cells): the largest offset is 2^31 - 1,
    which int32 holds; one more cell per sweep and it does not."""
    vs, ex = [1.0, 1.0, 1.0], [0.0, 1024.0, 0.0, 1024.0, 0.0, 1024.0]
    q = torch.tensor([[1023.5, 1023.5, 1023.5], [0.5, 0.5, 0.5]])
    want = [2 ** 30 - 1, 0, 2 ** 31 - 1, 2 ** 30]
    for dtype in (torch.int64, torch.int32):
        got = voxel_cells([q, q], voxel_size=vs, extents=ex, dtype=dtype, backend="native")
        assert got.dtype == dtype and got.tolist() == want
        assert voxel_cells_reference([q, q], voxel_size=vs, extents=ex, dtype=dtype).tolist() == want
    ex = [0.0, 1024.0, 0.0, 1024.0, 0.0, 1025.0]  # 2^30 + 2^20 cells a sweep
    with pytest.raises(ValueError, match="int32 cannot hold"):
        voxel_cells_reference([q, q], voxel_size=vs, extents=ex, dtype=torch.int32)
    with pytest.raises(RuntimeError, match="int32"):
        voxel_cells([q, q], voxel_size=vs, extents=ex, dtype=torch.int32, backend="native")


def test_int32_limit_reference():
    si = torch.tensor([0, 2519, 2520], dtype=torch.int32)
    c = voxel_cells_reference([ONE], si, 2520, dtype=torch.int32)
    assert c.dtype == torch.int32 and c.tolist() == [ONE_BEV, 2519 * CELLS + ONE_BEV, -1]
    with pytest.raises(ValueError, match="int32 cannot hold .*int64"):
        voxel_cells_reference([ONE], si, 2521, dtype=torch.int32)
    c = voxel_cells_reference([ONE], torch.tensor([2599, 0, 0]), 2600)
    assert c.tolist() == [2599 * CELLS + ONE_BEV, ONE_BEV, ONE_BEV]


def test_opcheck(native):
    g = torch.Generator().manual_seed(0)
    p = [torch.randn(200, 5, generator=g) * 3 for _ in range(3)]
    si32 = torch.randint(-1, 4, (200,), generator=g, dtype=torch.int32)
    tf = torch.from_numpy(random_poses(3, 1))
    samples = [([p[0], p[1], p[2]], None, 3, None, *SMALL, torch.int64, "bev"),
               ([p[0][:, :3], p[1].t().contiguous().t(), p[2]], None, 3, tf, *SMALL, torch.int32,
                "frames"),
               ([p[0]], si32, 3, None, *SMALL, torch.int32, "frames"),
               ([p[1]], si32.long(), 3, tf, *SMALL, torch.int64, "bev"),
               ([p[2][:0]], si32[:0], 2, None, *SMALL, torch.int64, "bev"),
               ([p[0], p[1][:0], p[2][:7]], None, 3, None, *SMALL, torch.int32, "bev")]
    for args in samples:
        torch.library.opcheck(torch.ops.priormotion.voxel_cells.default, args)


def op_args(**kw):
    """voxel_scatter's test arguments with an index dtype."""
    return scatter_op_args(**{"dtype": torch.int64, **kw})


# voxel_scatter's argument errors (same check function), less its output-dtype one; and ours.
CELL_BAD = [(kw, m) for kw, m in BAD if "dtype" not in kw] + [
    (dict(dtype=torch.float32), "dtype must be int32 or int64, got Float"),
    (dict(dtype=torch.uint8), "dtype must be int32 or int64, got Byte"),
    (dict(dtype=torch.bool), "dtype must be int32 or int64, got Bool"),
    (dict(dtype=torch.int16), "dtype must be int32 or int64, got Short"),
    (dict(points=[torch.zeros(5, 3)], sweep_index=torch.zeros(5, dtype=torch.int32),
          num_sweeps=2521, dtype=torch.int32), "int32"),
]


@pytest.mark.parametrize("kw,match", CELL_BAD, ids=[m[:30] for _, m in CELL_BAD])
def test_bad_inputs(native, kw, match):
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.voxel_cells(*op_args(**kw))


NON_AFFINE = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
NON_AFFINE[1, 3, 0] = 0.5
PY_BAD = [  # (exception, message, call)
    (ValueError, "at least one .* empty list", lambda: voxel_cells([])),
    (ValueError, "num_sweeps is required",
     lambda: voxel_cells(torch.zeros(4, 3), torch.zeros(4, dtype=torch.long))),
    (ValueError, r"transforms\[1\] must be affine \(bottom row \[0, 0, 0, 1\]\), got \[0.5,",
     lambda: voxel_cells([torch.zeros(4, 3)] * 2, transforms=NON_AFFINE)),
    (ValueError, "backend must be one of", lambda: voxel_cells([torch.zeros(4, 3)], backend="x")),
    (ValueError, "dtype must be int32 or int64, got torch.float32",
     lambda: voxel_cells_reference([torch.zeros(4, 3)], dtype=torch.float32)),
    (ValueError, "layout must be", lambda: voxel_cells_reference([torch.zeros(4, 3)], layout="x")),
    (ValueError, "voxel_size must be finite",
     lambda: voxel_cells_reference([torch.zeros(4, 3)], voxel_size=(0.25, -1, 0.4))),
]


@pytest.mark.parametrize("exc,match,fn", PY_BAD, ids=[m[:30] for _, m, _ in PY_BAD])
def test_python_api_errors(exc, match, fn):
    with pytest.raises(exc, match=match):
        fn()


def test_reference_backend_and_exports():
    import priormotion_rt as pm
    assert pm.ops.voxel_cells is voxel_cells and "voxel_cells" in pm.ops.__all__
    points, si = as_form(SWEEPS, "indexed32", "slice", "cpu")
    assert torch.equal(voxel_cells(points, si, 3, backend="reference"),
                       voxel_cells_reference(points, si, 3))


@pytest.mark.parametrize("backend", BACKENDS)
def test_conformance_grid(backend, conformance_sweeps):
    """The official nuScenes sweeps: the marked cells are the official voxelizer's grid."""
    sweeps, bev = conformance_sweeps
    pts = [torch.from_numpy(s) for s in sweeps]
    c = cells(pts, dtype=torch.int32, backend=backend)
    assert c.shape == (sum(len(s) for s in sweeps),)
    assert torch.equal(grid_of(c, (5, 256, 256, 13)).bool(), torch.from_numpy(bev))
    f = cells(pts, dtype=torch.int64, layout="frames", backend=backend)
    assert torch.equal(grid_of(f, (5, 13, 256, 256)),
                       torch.from_numpy(bev).permute(0, 3, 1, 2).to(torch.uint8))


# ---- the raw-points graph's prologue kernel (mark_mapped_cells_cuda) over device memory ----
# The engine runs it on mapped page-locked host memory (its default raw-points path), which
# compute-sanitizer's racecheck cannot follow; the hook runs the same kernel on a device copy.

def _staged(cells, seq, table):
    head = torch.tensor([len(cells), seq, *table, 0], dtype=torch.int64)  # MappedCellsHeader
    body = torch.tensor(cells, dtype=torch.int32)
    raw = torch.cat([head.view(torch.uint8), body.view(torch.uint8)])
    return raw.cuda()


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and _native.available()
                         and hasattr(_native._C, "_mark_mapped_cells_cuda")),
                    reason="needs a GPU and a CUDA build of the extension")
@pytest.mark.parametrize("n", [0, 3, 4, 37, 140_001])
def test_cuda_mark_mapped_cells_on_device_memory(n):
    """The grid is zeroed then 1 at each staged cell (negative and out-of-grid offsets skipped,
    duplicates harmless), the table is copied, the last block publishes the header's seq and
    resets the block counter for the next launch (two launches in a row)."""
    g = torch.Generator().manual_seed(n)
    numel = 256 * 256 * 13
    cells = torch.randint(-5, numel + 5, (n,), generator=g, dtype=torch.int32).tolist()
    grid = torch.full((numel,), 7, dtype=torch.uint8, device="cuda")  # stale values: zeroed first
    table = torch.zeros(5, dtype=torch.int64, device="cuda")
    done = torch.zeros(1, dtype=torch.int32, device="cuda")
    consumed = torch.zeros(1, dtype=torch.int64, device="cuda")
    for seq in (11, 12):
        rows = [c + seq for c in cells]  # a different cloud each launch
        _native._C._mark_mapped_cells_cuda(_staged(rows, seq, [seq, 2, 3, 4, 5]), grid, table,
                                           done, consumed)
        torch.cuda.synchronize()
        exp = torch.zeros(numel, dtype=torch.uint8)
        idx = torch.tensor([c for c in rows if 0 <= c < numel], dtype=torch.int64)
        exp[idx] = 1
        assert torch.equal(grid.cpu(), exp)
        assert table.tolist() == [seq, 2, 3, 4, 5]
        assert consumed.item() == seq and done.item() == 0
    # no table (the engine passes none without fresh outputs), and a header that overstates
    # its cells is refused before the kernel reads past the buffer
    _native._C._mark_mapped_cells_cuda(_staged([1, 2], 13, [0] * 5), grid, None, done, consumed)
    torch.cuda.synchronize()
    assert consumed.item() == 13 and grid[1].item() == 1 and int(grid.sum()) == 2
    bad = _staged([1, 2], 14, [0] * 5)
    bad[:8] = torch.tensor([1000], dtype=torch.int64).view(torch.uint8).cuda()
    with pytest.raises(RuntimeError, match="counts 1000 cells"):
        _native._C._mark_mapped_cells_cuda(bad, grid, None, done, consumed)
