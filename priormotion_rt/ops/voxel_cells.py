# SPDX-License-Identifier: Apache-2.0
"""voxel_cells: the sparse twin of voxel_scatter. Instead of the dense occupancy grid it returns,
for every input point, the flat offset of the cell the point marks in voxel_scatter's grid (or -1
where voxel_scatter drops it). :func:`voxel_cells` is the op (its docstring is the contract),
:func:`voxel_cells_reference` its plain PyTorch definition (the test oracle). The CUDA engine runs
it on the host to stage 4-byte cell offsets to the GPU instead of 12-byte points.
"""
from __future__ import annotations

import math

import torch

from priormotion_rt import _native
from priormotion_rt.ops.voxel_scatter import (DEFAULT_EXTENTS, DEFAULT_VOXEL_SIZE, _as_list,
                                              _call_args, grid_dims, output_shape)

OP = "voxel_cells"
INDEX_DTYPES = (torch.int32, torch.int64)
INT32_MAX = 2 ** 31 - 1


def has_kernel(device: torch.device | str) -> bool:
    """Whether the loaded extension has a voxel_cells kernel for this device type."""
    return _native.has_kernel(OP, device)


def cell_strides(voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS,
                 layout: str = "bev") -> tuple[int, int, int, int]:
    """(s_t, s_x, s_y, s_z): the element strides of sweep, x, y and z cells in voxel_scatter's
    C-contiguous output of that layout (s_t = cells per sweep)."""
    output_shape(1, voxel_size, extents, layout)  # ValueError for a bad grid or layout
    dx, dy, dz = grid_dims(voxel_size, extents)
    if layout == "bev":  # (T, X, Y, Z)
        return dx * dy * dz, dy * dz, dz, 1
    return dx * dy * dz, dy, 1, dx * dy  # "frames": (T, Z, X, Y)


def voxel_cells_reference(points, sweep_index: torch.Tensor | None = None,
                          num_sweeps: int | None = None, transforms: torch.Tensor | None = None,
                          voxel_size=DEFAULT_VOXEL_SIZE, extents=DEFAULT_EXTENTS,
                          dtype: torch.dtype = torch.int64, layout: str = "bev") -> torch.Tensor:
    """The plain PyTorch definition of the op (the test oracle); arguments as :func:`voxel_cells`.
    Deliberately simple: the binning of voxel_scatter_reference (float64 tensor math, boolean
    masks) on every point, then t * s_t + ix * s_x + iy * s_y + iz * s_z where kept, else -1."""
    points = _as_list(points)
    if num_sweeps is None:
        num_sweeps = len(points)
    if dtype not in INDEX_DTYPES:
        raise ValueError(f"dtype must be int32 or int64, got {dtype}")
    s_t, s_x, s_y, s_z = cell_strides(voxel_size, extents, layout)
    if dtype == torch.int32 and num_sweeps * s_t - 1 > INT32_MAX:  # the largest offset must fit
        raise ValueError(f"int32 cannot hold the offsets of {num_sweeps} sweeps x {s_t} cells "
                         f"(up to {num_sweeps} * {s_t} - 1 > 2^31 - 1): use dtype=torch.int64")
    dims = grid_dims(voxel_size, extents)
    device = points[0].device
    if sweep_index is None:  # concatenation order: all rows of points[0], then points[1], ...
        xyz = torch.cat([p[:, :3] for p in points])
        t = torch.cat([torch.full((p.shape[0],), i, dtype=torch.int64, device=device)
                       for i, p in enumerate(points)])
    else:  # the rows of the single points tensor, in order
        xyz, t = points[0][:, :3], sweep_index.long()
    keep = (t >= 0) & (t < num_sweeps)  # out-of-range sweeps are dropped (-1)
    t = torch.where(keep, t, 0)  # a valid row for the pose lookup; the point stays dropped
    if transforms is not None:  # as voxel_scatter_reference: ((R0 x + R1 y) + R2 z) + t0, fl32
        m = transforms.to(torch.float64)
        x, y, z = xyz.double().unbind(1)
        rows = [m[t, r, 0] * x + m[t, r, 1] * y + m[t, r, 2] * z + m[t, r, 3] for r in range(3)]
        xyz = torch.stack(rows, dim=1).float()
    lo32 = torch.tensor(extents[0::2], dtype=torch.float32, device=device)
    hi32 = torch.tensor(extents[1::2], dtype=torch.float32, device=device)
    keep &= ((xyz > lo32) & (xyz < hi32)).all(dim=1)  # float32 compares; NaN/Inf fail them
    v = torch.tensor([float(s) for s in voxel_size], dtype=torch.float64, device=device)
    off = torch.tensor([math.floor(float(e) / float(s)) for e, s in zip(extents[0::2], voxel_size)],
                       dtype=torch.float64, device=device)
    idx = torch.floor(xyz.double() / v) - off
    keep &= ((idx >= 0) & (idx < torch.tensor(dims, dtype=torch.float64, device=device))).all(1)
    idx = torch.where(keep[:, None], idx, 0.0).long()  # no NaN / huge value reaches the cast
    cell = t * s_t + idx[:, 0] * s_x + idx[:, 1] * s_y + idx[:, 2] * s_z
    return torch.where(keep, cell, -1).to(dtype)


def voxel_cells(points, sweep_index: torch.Tensor | None = None, num_sweeps: int | None = None,
                transforms: torch.Tensor | None = None, voxel_size=DEFAULT_VOXEL_SIZE,
                extents=DEFAULT_EXTENTS, dtype: torch.dtype = torch.int64, layout: str = "bev",
                backend: str = "auto") -> torch.Tensor:
    """Per-point cell offsets of T LiDAR sweeps: torch.ops.priormotion.voxel_cells, or the
    reference.

    Arguments as :func:`~priormotion_rt.ops.voxel_scatter.voxel_scatter` (points in the list or the
    indexed form, num_sweeps, transforms, voxel_size, extents, layout, backend), with the same
    checks, except:

    dtype:    the index dtype, torch.int32 or torch.int64 (the default)
    returns:  (N_total,) of that dtype on the points' device, one entry per input point in input
              order: list form, all rows of points[0], then points[1], ...; indexed form, the rows
              of the single points tensor. N_total = sum of N_t (list) or N (indexed).

    Entry i is the flat offset, in voxel_scatter's output for the same arguments (shape
    ``output_shape(num_sweeps, voxel_size, extents, layout)``, C-contiguous), of the cell point i
    marks: ``t * cells + ix * s_x + iy * s_y + iz * s_z`` with cells = D_x * D_y * D_z and the
    layout's strides ("bev" (T, X, Y, Z): s_x = D_y * D_z, s_y = D_z, s_z = 1; "frames"
    (T, Z, X, Y): s_x = D_y, s_y = 1, s_z = D_x * D_y; see :func:`cell_strides`). It is -1 where
    voxel_scatter drops the point. The binning is voxel_scatter's contract, rules 1-5, bit for bit
    (optional pose in float64 rounded to float32; strict float32 crop, so NaN/Inf give -1;
    float64 ``floor(p / v) - floor(min / v)``, -1 for an index outside [0, D) through rounding;
    indexed form: -1 for sweep_index outside [0, num_sweeps)). Duplicates give equal offsets.

    The defining invariant, for either dtype and layout::

        c = voxel_cells(...); g = torch.zeros(math.prod(shape), dtype=torch.uint8)
        g[c[c >= 0].long()] = 1
        g.view(shape) == voxel_scatter(..., dtype=torch.uint8, layout=layout)   # bit for bit

    Errors: the op raises RuntimeError "dtype must be int32 or int64, got ..." for another dtype,
    and for int32 where the largest offset, num_sweeps * cells - 1, exceeds 2^31 - 1 (use int64);
    every other message is voxel_scatter's (same check function), naming the argument.
    """
    points, num_sweeps, device = _call_args(points, sweep_index, num_sweeps, transforms)
    if _native.use_native(backend, OP, device):
        return torch.ops.priormotion.voxel_cells(
            points, sweep_index, int(num_sweeps), transforms, [float(v) for v in voxel_size],
            [float(e) for e in extents], dtype, layout)
    return voxel_cells_reference(points, sweep_index, num_sweeps, transforms, voxel_size, extents,
                                 dtype, layout)


if _native.available() and hasattr(torch.ops.priormotion, OP):
    @torch.library.register_fake("priormotion::voxel_cells")
    def _(points, sweep_index, num_sweeps, transforms, voxel_size, extents, dtype, layout):
        torch._check(len(points) >= 1, lambda: "points must hold at least one tensor")
        torch._check(dtype in INDEX_DTYPES, lambda: f"dtype must be int32 or int64, got {dtype}")
        cells = math.prod(grid_dims(voxel_size, extents))
        output_shape(num_sweeps, voxel_size, extents, layout)  # the layout check
        torch._check(dtype == torch.int64 or num_sweeps * cells - 1 <= INT32_MAX,
                     lambda: "int32 cannot hold the offsets: use dtype=torch.int64")
        n = points[0].shape[0] if sweep_index is not None else sum(p.shape[0] for p in points)
        return points[0].new_empty((n,), dtype=dtype)
