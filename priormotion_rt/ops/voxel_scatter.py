# SPDX-License-Identifier: Apache-2.0
"""voxel_scatter: LiDAR sweeps -> dense occupancy grids, MotionNet's ``voxelize_occupy`` for T
sweeps in one call. :func:`voxel_scatter` is the op (its docstring is the contract),
:func:`voxel_scatter_reference` its plain PyTorch definition (the test oracle), :func:`voxelize`
the user API (``pm.voxelize``: numpy or torch in, validated), :func:`voxel_indices` the official
data generator's sparse indices of a grid.
"""
from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
import torch

from priormotion_rt import _native

OP = "voxel_scatter"
DEFAULT_VOXEL_SIZE = (0.25, 0.25, 0.4)
DEFAULT_EXTENTS = (-32.0, 32.0, -32.0, 32.0, -3.0, 2.0)
LAYOUTS = ("bev", "frames")
OUTPUT_DTYPES = (torch.uint8, torch.bool, torch.float32, torch.float16, torch.bfloat16)
MAX_CELLS_PER_SWEEP = 2 ** 31
_INPUT_FLOATS = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
_NP_F32 = np.dtype(np.float32)  # native byte order


def grid_dims(voxel_size: Sequence[float] = DEFAULT_VOXEL_SIZE,
              extents: Sequence[float] = DEFAULT_EXTENTS) -> tuple[int, int, int]:
    """(D_x, D_y, D_z) = ceil(max / v) - floor(min / v) in float64; (256, 256, 13) by default.
    Raises ValueError for a grid the op refuses (see the module doc)."""
    voxel_size, extents = [float(v) for v in voxel_size], [float(e) for e in extents]
    if len(voxel_size) != 3:
        raise ValueError(f"voxel_size must have 3 values (vx, vy, vz), got {voxel_size}")
    if len(extents) != 6:
        raise ValueError("extents must have 6 values (x_min, x_max, y_min, y_max, z_min, z_max), "
                         f"got {extents}")
    dims = []
    for axis, v, lo, hi in zip("xyz", voxel_size, extents[0::2], extents[1::2]):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size}")
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"extents must be finite, got {extents}")
        if not lo < hi:
            raise ValueError(f"extents must have min < max, got {axis} range [{lo}, {hi}]")
        # float64 quotients; math.ceil/floor of a finite float are exact integers.
        q_hi, q_lo = hi / v, lo / v
        if not (math.isfinite(q_hi) and math.isfinite(q_lo)):
            raise ValueError(f"the grid must have 1 to {MAX_CELLS_PER_SWEEP} cells per sweep, "
                             f"got an infinite count along {axis}")
        dims.append(math.ceil(q_hi) - math.floor(q_lo))
    if min(dims) < 1 or math.prod(dims) > MAX_CELLS_PER_SWEEP:
        raise ValueError(f"the grid must have 1 to {MAX_CELLS_PER_SWEEP} cells per sweep, got "
                         f"{dims[0]} x {dims[1]} x {dims[2]} (extents {extents}, "
                         f"voxel_size {voxel_size})")
    return tuple(dims)


def output_shape(num_sweeps: int, voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS,
                 layout: str = "bev") -> tuple[int, int, int, int]:
    dx, dy, dz = grid_dims(voxel_size, extents)
    if layout == "bev":
        return (num_sweeps, dx, dy, dz)
    if layout == "frames":
        return (num_sweeps, dz, dx, dy)
    raise ValueError(f"layout must be 'bev' (T, X, Y, Z) or 'frames' (T, Z, X, Y), got {layout!r}")


def _check_affine(transforms: torch.Tensor) -> None:
    """Bottom rows exactly [0, 0, 0, 1]; shape and dtype errors are left to the op's checks."""
    if not (isinstance(transforms, torch.Tensor) and transforms.dim() == 3
            and transforms.shape[1:] == (4, 4)):
        return
    expect = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=transforms.dtype, device=transforms.device)
    bad = (transforms[:, 3, :] != expect).any(dim=1)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        raise ValueError(f"transforms[{i}] must be affine (bottom row [0, 0, 0, 1]), got "
                         f"{transforms[i, 3].tolist()}")


def has_kernel(device: torch.device | str) -> bool:
    """Whether the loaded extension has a voxel_scatter kernel for this device type."""
    return _native.has_kernel(OP, device)


def _as_list(points) -> list[torch.Tensor]:
    return [points] if isinstance(points, torch.Tensor) else list(points)


def _call_args(points, sweep_index, num_sweeps, transforms):
    """What voxel_scatter and voxel_cells check before the op: (points as a list, num_sweeps,
    the device that picks the kernel)."""
    points = _as_list(points)
    if not points:  # the dispatcher cannot route a call without tensors
        raise ValueError("points must hold at least one (N, >=3) tensor, got an empty list")
    if num_sweeps is None:
        if sweep_index is not None:
            raise ValueError("num_sweeps is required with sweep_index")
        num_sweeps = len(points)
    if transforms is not None:
        _check_affine(transforms)
    device = points[0].device if isinstance(points[0], torch.Tensor) else torch.device("cpu")
    return points, num_sweeps, device


def voxel_scatter_reference(points, sweep_index: torch.Tensor | None = None,
                            num_sweeps: int | None = None, transforms: torch.Tensor | None = None,
                            voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS,
                            dtype: torch.dtype = torch.uint8, layout: str = "bev") -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle); arguments as :func:`voxel_scatter`.
    Deliberately simple: float64 tensor math, boolean masks, one index_put_."""
    points = _as_list(points)
    if num_sweeps is None:
        num_sweeps = len(points)
    if dtype not in OUTPUT_DTYPES:
        raise ValueError(f"dtype must be one of {OUTPUT_DTYPES}, got {dtype}")
    shape = output_shape(num_sweeps, voxel_size, extents, layout)
    dims = grid_dims(voxel_size, extents)
    device = points[0].device
    if sweep_index is None:
        xyz = torch.cat([p[:, :3] for p in points])
        t = torch.cat([torch.full((p.shape[0],), i, dtype=torch.int64, device=device)
                       for i, p in enumerate(points)])
    else:
        t = sweep_index.long()
        keep = (t >= 0) & (t < num_sweeps)  # out-of-range sweeps are dropped
        xyz, t = points[0][:, :3][keep], t[keep]
    if transforms is not None:
        m = transforms.to(torch.float64)
        x, y, z = xyz.double().unbind(1)
        rows = [m[t, r, 0] * x + m[t, r, 1] * y + m[t, r, 2] * z + m[t, r, 3] for r in range(3)]
        xyz = torch.stack(rows, dim=1).float()
    lo32 = torch.tensor(extents[0::2], dtype=torch.float32, device=device)
    hi32 = torch.tensor(extents[1::2], dtype=torch.float32, device=device)
    inside = ((xyz > lo32) & (xyz < hi32)).all(dim=1)  # float32 compares; NaN/Inf fail them
    # A (3,) tensor divisor, not a Python scalar: no device may turn it into a reciprocal multiply.
    v = torch.tensor([float(s) for s in voxel_size], dtype=torch.float64, device=device)
    off = torch.tensor([math.floor(float(e) / float(s)) for e, s in zip(extents[0::2], voxel_size)],
                       dtype=torch.float64, device=device)
    idx = torch.floor(xyz.double() / v) - off
    inside &= ((idx >= 0) & (idx < torch.tensor(dims, dtype=torch.float64, device=device))).all(1)
    idx, t = idx[inside].long(), t[inside]
    grid = torch.zeros((num_sweeps, *dims), dtype=dtype, device=device)
    grid[t, idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    if layout == "frames":
        grid = grid.permute(0, 3, 1, 2).contiguous()
    assert grid.shape == shape
    return grid


def voxel_scatter(points, sweep_index: torch.Tensor | None = None, num_sweeps: int | None = None,
                  transforms: torch.Tensor | None = None, voxel_size=DEFAULT_VOXEL_SIZE,
                  extents=DEFAULT_EXTENTS, dtype: torch.dtype = torch.uint8, layout: str = "bev",
                  backend: str = "auto") -> torch.Tensor:
    """Dense occupancy of T LiDAR sweeps: torch.ops.priormotion.voxel_scatter, or the reference.

    points:      list of T tensors (N_t, C>=3) float32 (x, y, z; other columns ignored; any
                 strides, e.g. a column slice of an (N, 5) array), sweep_index None; or one
                 (N, C>=3) float32 tensor (or a list of exactly one) with sweep_index (N,)
                 int32/int64 on the same device
    num_sweeps:  T; defaults to len(points) in the list form, required with sweep_index
    transforms:  (T, 4, 4) float64 or None: sweep t's pose into the current frame; affine
    voxel_size:  (vx, vy, vz) metres, finite and > 0
    extents:     (x_min, x_max, y_min, y_max, z_min, z_max), finite, min < max
    dtype:       uint8, bool, float32, float16 or bfloat16
    layout:      "bev" -> (T, D_x, D_y, D_z) (MotionNet's [T, H=x, W=y, Z]) or
                 "frames" -> (T, D_z, D_x, D_y) (what the 2D convolutions read)
    backend:     "auto" | "native" | "reference"
    returns:     the grid on the points' device: 1 where at least one point falls, else 0.

    The contract (identical in every native kernel and in :func:`voxel_scatter_reference`):

    1. Transform (optional): ``x' = fl32(((R00*x + R01*y) + R02*z) + t0)``, likewise y and z:
       float64 arithmetic on the float32 point, each product and sum rounded (no FMA), then
       rounded to float32. Binning then proceeds exactly as if ``p'`` had been passed: bit-exact
       against "transform in float64 with that expression, cast to float32, voxelize". (A
       matmul-based transform may differ in the last float64 bit, which changes a float32
       coordinate with probability ~2^-28.) The bottom row must be exactly [0, 0, 0, 1]: this
       wrapper raises ValueError otherwise (the op itself reads only the top 3 rows).
    2. Crop: strict ``min < p < max`` per axis, compared in float32 against the extent rounded to
       float32 (what numpy does with a float32 array and a Python float; the official code relies
       on it). NaN and +-Inf coordinates fail these compares: they are dropped.
    3. Index: ``floor(float64(p) / v) - floor(min / v)`` in float64, a true division. A point
       whose index falls outside [0, D_i) through rounding is dropped (a defensive check: with the
       default grid it cannot happen, as x, y: p / 0.25 is exact and z: p / 0.4 for p in (-3, 2)
       lies in (-7.5, 5)).
    4. Grid: ``D_i = ceil(max_i / v_i) - floor(min_i / v_i)`` in float64: 256 x 256 x 13 with the
       defaults. At most 2^31 cells per sweep (an error otherwise); offsets are int64, so
       T x cells may exceed 2^31.
    5. Indexed form: points whose sweep_index lies outside [0, num_sweeps) are dropped by the op,
       on every device; :func:`voxelize` raises for them instead (unless ``check=False``).
    6. Duplicates are idempotent; empty clouds (N = 0) give all-zero grids.

    Errors: the op raises RuntimeError naming the argument and what it got (shapes, dtypes,
    devices, num_sweeps, voxel_size, extents, dtype, layout, grid size).
    """
    points, num_sweeps, device = _call_args(points, sweep_index, num_sweeps, transforms)
    if _native.use_native(backend, OP, device):
        return torch.ops.priormotion.voxel_scatter(
            points, sweep_index, int(num_sweeps), transforms, [float(v) for v in voxel_size],
            [float(e) for e in extents], dtype, layout)
    return voxel_scatter_reference(points, sweep_index, num_sweeps, transforms, voxel_size, extents,
                                   dtype, layout)


def _to_tensor(a, name: str, device) -> torch.Tensor:
    if isinstance(a, np.ndarray):
        if a.dtype.kind not in "fiub":
            raise TypeError(f"{name} must be a numeric array, got dtype {a.dtype}")
        if not a.dtype.isnative or min(a.strides, default=0) < 0:
            a = np.array(a, dtype=a.dtype.newbyteorder("="))  # torch reads neither
        if a.flags.writeable:
            t = torch.from_numpy(a)
        else:  # torch warns for read-only arrays: we never write through the view
            with warnings.catch_warnings():  # (per frame and sweep: only where it is needed)
                warnings.simplefilter("ignore", UserWarning)
                t = torch.from_numpy(a)
    elif isinstance(a, torch.Tensor):
        t = a
    else:
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(a).__name__}")
    return t if device is None else t.to(device)


def _points_f32(a, name: str, device) -> torch.Tensor:
    # The usual frame: a writeable, C-contiguous, native float32 (N, >=3) numpy array, viewed as is
    # (what the checks below would conclude, in ~1 us a sweep less of Python).
    if (device is None and type(a) is np.ndarray and a.dtype == _NP_F32 and a.ndim == 2
            and a.shape[1] >= 3 and a.flags.c_contiguous and a.flags.writeable):
        return torch.from_numpy(a)
    t = _to_tensor(a, name, device)
    if t.dtype not in _INPUT_FLOATS:
        raise TypeError(f"{name} must be float32, float64, float16 or bfloat16, got {t.dtype}")
    if t.dim() != 2 or t.shape[1] < 3:
        raise ValueError(f"{name} must be (N, >=3) (x, y, z, ...), got shape {tuple(t.shape)}")
    return t if t.dtype == torch.float32 else t.to(torch.float32)  # per frame and sweep: no call


def check_transforms(transforms, device=None, check: bool = True) -> torch.Tensor | None:
    """voxelize's ``transforms``: None, or a (T, 4, 4) float64 tensor on `device` (None: where it
    is), checked finite when `check` (ValueError; TypeError for a non-float array)."""
    if transforms is None:
        return None
    tf = _to_tensor(transforms, "transforms", device)
    if not tf.is_floating_point():
        raise TypeError(f"transforms must be a float array, got {tf.dtype}")
    tf = tf.to(torch.float64)
    if tf.dim() != 3 or tf.shape[1:] != (4, 4):
        raise ValueError(f"transforms must be (T, 4, 4), got shape {tuple(tf.shape)}")
    if check and not bool(torch.isfinite(tf).all()):
        raise ValueError("transforms must be finite")
    return tf


def check_sweeps(sweeps, transforms=None) -> tuple[list[torch.Tensor], torch.Tensor | None]:
    """The list form of voxelize's inputs, validated and converted exactly as voxelize does it, but
    left where they are (host arrays stay on the host): (T float32 (N, >=3) tensors, (T, 4, 4)
    float64 or None). The runtime's engines take these and stage them to the device themselves."""
    if not isinstance(sweeps, (list, tuple)) or len(sweeps) == 0:
        raise ValueError("sweeps must be a non-empty list of (N, >=3) point arrays")
    pts = [_points_f32(s, f"sweeps[{i}]", None) for i, s in enumerate(sweeps)]
    tf = check_transforms(transforms)
    if tf is not None and tf.shape[0] != len(pts):
        raise ValueError(f"transforms must be (T, 4, 4) with T = {len(pts)} sweeps, got shape "
                         f"{tuple(tf.shape)}")
    return pts, tf


def voxelize(sweeps, transforms=None, *, sweep_index=None, num_sweeps: int | None = None,
             voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS,
             dtype: torch.dtype = torch.uint8, layout: str = "bev", device=None, check: bool = True,
             backend: str = "auto") -> torch.Tensor:
    """Voxelize T LiDAR sweeps into MotionNet's input grid: ``pm.voxelize(sweeps)``.

    sweeps:      list of T point arrays (numpy or torch) (N_t, >=3) x, y, z, ..., oldest first; or
                 one (N, >=3) array with ``sweep_index=`` (N,) integers and ``num_sweeps=`` (or
                 ``transforms``) giving T; a single array without sweep_index is one sweep.
                 float32 is used as is (no copy); float64 is rounded to nearest float32 (numpy's
                 ``astype(np.float32)``); float16/bfloat16 widen exactly. Other dtypes: TypeError.
    transforms:  (T, 4, 4) numpy/torch of any float dtype (converted to float64): sweep t's pose
                 into the current frame, applied before binning (see the module doc).
    device:      where to compute and return; default: the first torch input's device, else CPU.
    check:       validate (ValueError): sweep_index in [0, T), finite transforms. With
                 check=False out-of-range sweep indices are silently dropped, as the op does.
    returns:     (T, 256, 256, 13) uint8 with the defaults ((T, D_z, D_x, D_y) for "frames").
    """
    if device is None:
        cands = sweeps if isinstance(sweeps, (list, tuple)) else [sweeps]
        device = next((s.device for s in [*cands, transforms, sweep_index]
                       if isinstance(s, torch.Tensor)), torch.device("cpu"))
    device = torch.device(device)
    if isinstance(sweeps, (np.ndarray, torch.Tensor)):
        pts = [_points_f32(sweeps, "sweeps", device)]
    elif isinstance(sweeps, (list, tuple)):
        if sweep_index is not None:
            if len(sweeps) != 1:
                raise ValueError(f"with sweep_index, sweeps must be one (N, >=3) array, got a list "
                                 f"of {len(sweeps)}")
        elif len(sweeps) == 0:
            raise ValueError("sweeps must hold at least one (N, >=3) point array, got an empty "
                             "list")
        pts = [_points_f32(s, f"sweeps[{i}]", device) for i, s in enumerate(sweeps)]
    else:
        raise TypeError("sweeps must be a list of (N, >=3) point arrays or one array with "
                        f"sweep_index, got {type(sweeps).__name__}")

    tf = check_transforms(transforms, device, check)

    si = None
    if sweep_index is not None:
        si = _to_tensor(sweep_index, "sweep_index", device)
        if si.dtype.is_floating_point or si.dtype.is_complex or si.dtype == torch.bool:
            raise TypeError(f"sweep_index must be an integer array, got {si.dtype}")
        if si.dtype not in (torch.int32, torch.int64):
            si = si.to(torch.int64)
        if si.dim() != 1 or si.shape[0] != pts[0].shape[0]:
            raise ValueError(f"sweep_index must be (N,) = ({pts[0].shape[0]},), got shape "
                             f"{tuple(si.shape)}")
        if num_sweeps is None:
            if tf is None:
                raise ValueError("num_sweeps is required with sweep_index (or pass transforms)")
            num_sweeps = tf.shape[0]
        if check and si.numel() > 0:
            lo, hi = int(si.min()), int(si.max())
            if lo < 0 or hi >= num_sweeps:
                bad = int(((si < 0) | (si >= num_sweeps)).sum())
                raise ValueError(f"sweep_index must lie in [0, num_sweeps={num_sweeps}), got "
                                 f"values in [{lo}, {hi}] ({bad} points outside); pass "
                                 "check=False to drop them")
    else:
        num_sweeps = len(pts)
    if tf is not None and tf.shape[0] != num_sweeps:
        raise ValueError(f"transforms must be (T, 4, 4) with T = {num_sweeps} sweeps, got shape "
                         f"{tuple(tf.shape)}")
    if dtype not in OUTPUT_DTYPES:
        raise TypeError(f"dtype must be one of uint8, bool, float32, float16, bfloat16, got "
                        f"{dtype}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be 'bev' or 'frames', got {layout!r}")
    grid_dims(voxel_size, extents)  # ValueError naming voxel_size / extents
    return voxel_scatter(pts, si, num_sweeps, tf, voxel_size, extents, dtype, layout, backend)


def voxel_indices(grid: torch.Tensor) -> list[torch.Tensor]:
    """Occupied voxels of a "bev" grid (T, X, Y, Z), per sweep: T int32 tensors (N_t, 3) of
    (x, y, z) indices sorted lexicographically (torch.nonzero order), i.e. the official data
    generator's ``voxel_indices_i``."""
    if not isinstance(grid, torch.Tensor):
        raise TypeError(f"grid must be a torch tensor, got {type(grid).__name__}")
    if grid.dim() != 4:
        raise ValueError(f"grid must be a 'bev' grid (T, X, Y, Z), got shape {tuple(grid.shape)}")
    return [torch.nonzero(g).to(torch.int32) for g in grid.unbind(0)]


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::voxel_scatter")
    def _(points, sweep_index, num_sweeps, transforms, voxel_size, extents, dtype, layout):
        torch._check(len(points) >= 1, lambda: "points must hold at least one tensor")
        shape = output_shape(num_sweeps, voxel_size, extents, layout)
        return points[0].new_empty(shape, dtype=dtype)
