# SPDX-License-Identifier: Apache-2.0
"""window_attention (TSA, SSA, PCA): native kernels against a float64 run of the reference cores in
priormotion_rt.models.attention, awkward shapes and layouts, the portable engine, bad input."""
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from conftest import DEVICES, REPO, cpu_flags, run_under_capability
from priormotion_rt.models import attention as A
from priormotion_rt.ops.window_attention import (window_attention_pca, window_attention_ssa,
                                                 window_attention_tsa)

# Tolerances against the float64 reference. float32: absolute + relative (unit-scale inputs).
# bfloat16/float16: flash-attention's rule, error(kernel) <= FACTOR * error(reference core run in
# that dtype) + FLOOR * max|out| (the floor covers cases the reference gets exactly right, e.g. one
# key, where both errors are a rounding of the output).
TOL = {
    torch.float32: {"atol": 2e-5, "rtol": 1e-5},
    torch.bfloat16: {"factor": 2.0, "floor": 2.0 ** -8},
    torch.float16: {"factor": 2.0, "floor": 2.0 ** -11},
}
DTYPES = list(TOL)
HEAD_DIMS = [16, 32, 64]


def randn(*shape, device="cpu", seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(*shape, generator=g, dtype=torch.float64) * scale).to(device)


def check(out, core, args, dtype):
    """out: the kernel's result for args cast to dtype; core(*args) in float64 is the oracle."""
    assert out.dtype == dtype
    def cast(dt):
        return [a.to(dt) if torch.is_tensor(a) and a.is_floating_point() else a for a in args]

    hi = cast(torch.float64)
    ref = core(*hi)
    assert out.shape == ref.shape
    assert torch.isfinite(out).all(), "every output element must be written and finite"
    err = (out.double() - ref).abs().max().item() if out.numel() else 0.0
    tol = TOL[dtype]
    if dtype == torch.float32:
        bound = tol["atol"] + tol["rtol"] * ref.abs().max().item() if ref.numel() else 0.0
    else:
        ref_err = (core(*cast(dtype)).double() - ref).abs().max().item() if ref.numel() else 0.0
        bound = tol["factor"] * ref_err + tol["floor"] * max(ref.abs().max().item(), 1.0)
    assert err <= bound, f"max error {err:.3g} > bound {bound:.3g}"
    return bound


def on_cpu(x):
    return x.cpu() if torch.is_tensor(x) else x


def check_op(op, op_args, core, core_args, dtype):
    """op(*op_args) against the float64 core; a CUDA result also against the CPU op on the same
    inputs (each is within `bound` of the truth, so they are within 2 * bound of each other)."""
    out = op(*op_args)
    bound = check(out, core, core_args, dtype)
    if out.is_cuda:
        cpu = op(*[on_cpu(a) for a in op_args])
        diff = (out.cpu().double() - cpu.double()).abs().max().item() if out.numel() else 0.0
        assert diff <= 2 * bound, f"CUDA vs CPU op: {diff:.3g} > {2 * bound:.3g}"
    return out


def tsa_core(qkv, heads):
    return A.temporal_self_attention(qkv, heads)


def pca_core(q, k, v, heads, kv):
    return A.cross_attention_pca(q, k, v, heads, kv)


def tsa_native(qkv, heads):
    return window_attention_tsa(qkv, heads, backend="native")


def ssa_native(qkv, heads, window, shift, table):
    return window_attention_ssa(qkv, heads, window, shift, table, backend="native")


def pca_native(q, k, v, heads, kv):
    return window_attention_pca(q, k, v, heads, kv, backend="native")


# --------------------------------------------------------------------------------------------
# TSA
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", HEAD_DIMS)
@pytest.mark.parametrize("n, t", [(5, 20), (3, 7), (4, 1), (2, 33)])
def test_tsa_matches_reference(device, dtype, d, n, t):
    heads = 4
    qkv = randn(n, t, 3 * heads * d, device=device, seed=t)
    check_op(tsa_native, (qkv.to(dtype), heads), tsa_core, (qkv, heads), dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("heads, d", [(1, 16), (3, 8), (2, 5), (1, 80)])
def test_tsa_other_heads_and_head_dims(device, heads, d):
    qkv = randn(6, 20, 3 * heads * d, device=device, seed=d)
    for dtype in DTYPES:
        check_op(tsa_native, (qkv.to(dtype), heads), tsa_core, (qkv, heads), dtype)


def strided_layouts(make, width, dtype):
    """Views of make(shape) in dtype (cast first: .to() of a slice would be contiguous again) whose
    last axis has `width` channels: a misaligned channel slice, a 16-byte aligned channel slice, and
    a stride-2 channel axis (the only layout the ops copy)."""
    return {"slice_misaligned": make(width + 11).to(dtype)[..., 3:3 + width],
            "slice_aligned": make(width + 16).to(dtype)[..., 8:8 + width],
            "channel_stride_2": make(2 * width).to(dtype)[..., ::2]}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_tsa_strided_inputs(device, dtype):
    heads, c = 4, 64
    layouts = strided_layouts(lambda w: randn(6, 20, w, device=device), 3 * c, dtype)
    layouts["token_major"] = randn(20, 6, 3 * c, device=device).to(dtype).transpose(0, 1)
    for name, x in layouts.items():
        assert not x.is_contiguous(), name
        check_op(tsa_native, (x, heads), tsa_core, (x.double(), heads), dtype)
        assert torch.equal(tsa_native(x, heads), tsa_native(x.contiguous(), heads)), name


@pytest.mark.parametrize("device", DEVICES)
def test_tsa_empty(device):
    for shape in [(0, 20, 192), (4, 0, 192)]:
        out = window_attention_tsa(torch.randn(shape, device=device), 4, backend="native")
        assert out.shape == shape[:2] + (64,) and out.device.type == device


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_tsa_nan_stays_in_its_rows(device, dtype):
    qkv = randn(3, 20, 192).to(dtype)
    qkv[1, 5, 0] = float("nan")  # q of token 5, head 0, sequence 1
    out = window_attention_tsa(qkv.to(device), 4, backend="native").cpu()
    assert out[1, 5, :16].isnan().all()
    bad = torch.zeros_like(out, dtype=torch.bool)
    bad[1, 5, :16] = True
    assert torch.isfinite(out[~bad]).all()


# --------------------------------------------------------------------------------------------
# SSA
# --------------------------------------------------------------------------------------------
def ssa_inputs(b, gh, gw, window, heads, d, device="cpu", seed=0):
    qkv = randn(b, gh * window, gw * window, 3 * heads * d, device=device, seed=seed)
    table = randn((2 * window - 1) ** 2, heads, device=device, seed=seed + 1, scale=0.5)
    return qkv, table


def ssa_core(qkv, heads, window, shift, table):
    return A.window_attention_ssa(qkv, heads, window, shift, table)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", HEAD_DIMS)
@pytest.mark.parametrize("window", [4, 7, 8])
@pytest.mark.parametrize("shift_kind", ["none", "one", "half", "last"])
def test_ssa_matches_reference(device, dtype, d, window, shift_kind):
    shift = {"none": 0, "one": 1, "half": window // 2, "last": window - 1}[shift_kind]
    qkv, table = ssa_inputs(2, 2, 3, window, 4, d, device=device, seed=window + shift)
    check_op(ssa_native, (qkv.to(dtype), 4, window, shift, table.float()),
             lambda q, tb: ssa_core(q, 4, window, shift, tb), (qkv, table), dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("window, shift", [(8, 4), (5, 2), (3, 0)])
def test_ssa_one_window_grid_and_table_in_input_dtype(device, window, shift):
    qkv, table = ssa_inputs(1, 1, 1, window, 2, 16, device=device, seed=3)  # one window
    for dtype in DTYPES:
        # the table in the input dtype is exact in fp32: compare against the rounded table
        check_op(ssa_native, (qkv.to(dtype), 2, window, shift, table.to(dtype)),
                 lambda q, tb: ssa_core(q, 2, window, shift, tb),
                 (qkv, table.to(dtype).double()), dtype)


@pytest.mark.parametrize("device", DEVICES)
def test_ssa_realistic_grid(device):
    qkv, table = ssa_inputs(1, 8, 8, 8, 4, 16, device=device, seed=5)  # 64 x 64 cells, as in RVpE
    for shift in (0, 4):
        check_op(ssa_native, (qkv.float(), 4, 8, shift, table.float()),
                 lambda q, tb: ssa_core(q, 4, 8, shift, tb), (qkv, table), torch.float32)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_ssa_strided_inputs(device, dtype):
    window, heads, d = 4, 2, 16
    c3 = 3 * heads * d
    layouts = strided_layouts(lambda w: randn(2, 8, 12, w, device=device), c3, dtype)
    layouts["swapped"] = randn(2, 12, 8, c3, device=device).to(dtype).transpose(1, 2)
    table = randn(heads, (2 * window - 1) ** 2, device=device, scale=0.5).t()  # transposed table
    for name, x in layouts.items():
        assert not x.is_contiguous(), name
        check_op(ssa_native, (x, heads, window, 2, table.float()),
                 lambda q, tb: ssa_core(q, heads, window, 2, tb), (x.double(), table), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_ssa_other_regions_never_read(dtype, device="cpu"):
    """Shifted windows, CPU kernels: a token never pairs with the tokens of another region of its
    window, so NaN/Inf in one token's k and v stay in its region. The reference gives those pairs
    softmax weight exactly 0 and then multiplies the Inf by it, so there it is NaN (the documented
    difference, as for PCA's masked keys). The CUDA tensor-core path multiplies the zero weights
    by v as the reference does, so this is a CPU guarantee only (window_attention.py)."""
    window, shift, heads, d = 4, 2, 2, 16
    qkv, table = ssa_inputs(1, 2, 3, window, heads, d, device=device, seed=21)  # 8 x 12 cells
    hh, ww, c = qkv.shape[1], qkv.shape[2], heads * d
    dirty = qkv.clone()
    dirty[0, hh - 1, ww - 1, c:2 * c] = float("nan")  # its k, then its v
    dirty[0, hh - 1, ww - 1, 2 * c:] = float("inf")
    clean_out = ssa_native(qkv.to(dtype), heads, window, shift, table.float())
    out = ssa_native(dirty.to(dtype), heads, window, shift, table.float())
    # After the cyclic shift, (H-1, W-1) shares the last window with the grid's corners (0, 0),
    # (0, W-1) and (H-1, 0), each in another region; (H-2, W-2) is in its own region.
    for y, x in [(0, 0), (0, ww - 1), (hh - 1, 0)]:
        assert torch.isfinite(out[0, y, x]).all() and torch.equal(out[0, y, x], clean_out[0, y, x])
    assert out[0, hh - 2, ww - 2].isnan().all()
    changed = (out != clean_out) | out.isnan()
    assert changed.any(-1).sum().item() == (window - shift) ** 2  # the region's tokens only
    ref = ssa_core(dirty.double(), heads, window, shift, table.double())
    assert ref[0, 0, 0].isnan().all()


@pytest.mark.parametrize("device", DEVICES)
def test_ssa_empty(device):
    qkv, table = ssa_inputs(1, 1, 1, 4, 4, 16, device=device)
    assert window_attention_ssa(qkv[:0].float(), 4, 4, 2, table.float(),
                                backend="native").shape == (0, 4, 4, 64)
    empty_grid = torch.zeros(2, 0, 8, 192, device=device)
    assert window_attention_ssa(empty_grid, 4, 4, 0, table.float(),
                                backend="native").shape == (2, 0, 8, 64)


# --------------------------------------------------------------------------------------------
# PCA
# --------------------------------------------------------------------------------------------
def pca_inputs(b, nq, nk, heads, d, device="cpu", seed=0, p_valid=0.6):
    c = heads * d
    q, k, v = (randn(b, n, c, device=device, seed=seed + i) for i, n in enumerate((nq, nk, nk)))
    g = torch.Generator().manual_seed(seed + 7)
    kv = (torch.rand(b, nk, generator=g) < p_valid).to(device)
    if b > 1:
        kv[1] = False  # a sample without valid keys: zeros
    if b > 2:
        kv[2] = True
    return q, k, v, kv


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", HEAD_DIMS)
@pytest.mark.parametrize("nq, nk", [(37, 11), (300, 64), (3, 1), (1, 64), (17, 100)])
def test_pca_matches_reference(device, dtype, d, nq, nk):
    q, k, v, kv = pca_inputs(3, nq, nk, 4, d, device=device, seed=nq + nk)
    out = check_op(pca_native, (q.to(dtype), k.to(dtype), v.to(dtype), 4, kv),
                   lambda *a: pca_core(*a[:3], 4, a[3]), (q, k, v, kv), dtype)
    assert (out[1] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_pca_no_keys_and_all_masked(device, dtype):
    q, k, v, kv = pca_inputs(2, 9, 0, 4, 16, device=device)
    out = window_attention_pca(q.to(dtype), k.to(dtype), v.to(dtype), 4, kv, backend="native")
    assert out.shape == (2, 9, 64) and (out == 0).all()
    q, k, v, kv = pca_inputs(2, 9, 5, 4, 16, device=device)
    kv[:] = False
    k[0, 0, 0] = float("nan")  # a masked key's content is never read
    v[0, 1, 3] = float("inf")
    out = window_attention_pca(q.to(dtype), k.to(dtype), v.to(dtype), 4, kv, backend="native")
    assert (out == 0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("nk", [7, 64, 100])
def test_pca_masked_keys_never_read(device, dtype, nk):
    """NaN/Inf in the k or v of invalid keys of a sample with valid keys: same output as zeros."""
    q, k, v, kv = pca_inputs(2, 40, nk, 4, 16, device=device, seed=nk)
    kv[1, :2] = True  # both samples keep valid keys
    dirty_k, dirty_v = k.clone(), v.clone()
    dirty_k[~kv] = float("nan")
    dirty_v[~kv] = float("inf")
    clean = pca_native(q.to(dtype), k.to(dtype), v.to(dtype), 4, kv)
    dirty = pca_native(q.to(dtype), dirty_k.to(dtype), dirty_v.to(dtype), 4, kv)
    assert torch.isfinite(dirty).all() and torch.equal(clean, dirty)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_pca_strided_inputs(device, dtype):
    q, k, v, kv = pca_inputs(3, 40, 12, 4, 16, device=device, seed=11)
    kv_t = torch.cat([k, v], dim=-1).to(dtype)  # the model's kv projection, chunked: slices
    k_s, v_s = kv_t.chunk(2, dim=-1)
    q_t = randn(40, 3, 64, device=device).to(dtype).transpose(0, 1)  # (Nq, B, C) storage
    valid = torch.cat([kv, kv], dim=1)[:, ::2]  # strided bool mask
    for q_x in [q_t, *strided_layouts(lambda w: randn(3, 40, w, device=device), 64,
                                      dtype).values()]:
        check_op(pca_native, (q_x, k_s, v_s, 4, valid), lambda *a: pca_core(*a[:3], 4, a[3]),
                 (q_x.double(), k_s.double(), v_s.double(), valid), dtype)


@pytest.mark.parametrize("device", DEVICES)
def test_pca_empty(device):
    q, k, v, kv = pca_inputs(2, 0, 5, 4, 16, device=device)
    assert window_attention_pca(q.float(), k.float(), v.float(), 4, kv,
                                backend="native").shape == (2, 0, 64)
    q, k, v, kv = pca_inputs(1, 4, 5, 4, 16, device=device)
    assert window_attention_pca(q[:0].float(), k[:0].float(), v[:0].float(), 4, kv[:0],
                                backend="native").shape == (0, 4, 64)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_design_shapes(dtype):
    """RVpE's shapes: TSA 4096 sequences x 20 tokens, PCA 4096 cells x 64 instances."""
    qkv = randn(4096, 20, 192, seed=1)
    check(window_attention_tsa(qkv.to(dtype), 4, backend="native"), tsa_core, (qkv, 4), dtype)
    q, k, v, kv = pca_inputs(1, 4096, 64, 4, 16, seed=2, p_valid=0.75)
    out = window_attention_pca(q.to(dtype), k.to(dtype), v.to(dtype), 4, kv, backend="native")
    check(out, lambda *a: pca_core(*a[:3], 4, a[3]), (q, k, v, kv), dtype)


# --------------------------------------------------------------------------------------------
# CUDA only: realistic sizes per head dim, the CUDA-core fallbacks for fp16/bf16, partial head
# groups, CUDA graphs, the device checks
# --------------------------------------------------------------------------------------------
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", HEAD_DIMS)
def test_cuda_realistic_sizes(dtype, d):
    """RVpE's shapes with 4 heads of d: TSA 4096 sequences x 20 tokens, SSA 2 x 64 x 64 cells in
    8 x 8 windows (shift 0 and 4), PCA 3 samples x 4096 cells x 64 instances."""
    qkv = randn(4096, 20, 12 * d, device="cuda", seed=1)
    check_op(tsa_native, (qkv.to(dtype), 4), tsa_core, (qkv, 4), dtype)
    sqkv, table = ssa_inputs(2, 8, 8, 8, 4, d, device="cuda", seed=2)
    for shift in (0, 4):
        check_op(ssa_native, (sqkv.to(dtype), 4, 8, shift, table.float()),
                 lambda q, tb: ssa_core(q, 4, 8, shift, tb), (sqkv, table), dtype)
    q, k, v, kv = pca_inputs(3, 4096, 64, 4, d, device="cuda", seed=3, p_valid=0.75)
    out = check_op(pca_native, (q.to(dtype), k.to(dtype), v.to(dtype), 4, kv),
                   lambda *a: pca_core(*a[:3], 4, a[3]), (q, k, v, kv), dtype)
    assert (out[1] == 0).all()


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_fallback_paths(dtype):
    """Shapes the tensor-core kernel leaves to the CUDA cores: more than 64 keys per tile (TSA
    T = 80, SSA windows 9 and 12, PCA 100 instances) and head dims other than 16/32/64."""
    qkv = randn(7, 80, 192, device="cuda", seed=4)
    check_op(tsa_native, (qkv.to(dtype), 4), tsa_core, (qkv, 4), dtype)
    for window, shift, d in [(9, 4, 16), (12, 6, 32), (4, 2, 5), (8, 4, 80)]:
        sqkv, table = ssa_inputs(1, 2, 2, window, 2, d, device="cuda", seed=window)
        check_op(ssa_native, (sqkv.to(dtype), 2, window, shift, table.float()),
                 lambda q, tb: ssa_core(q, 2, window, shift, tb), (sqkv, table), dtype)
    for nk, d in [(100, 16), (20, 5), (20, 8), (20, 80)]:
        q, k, v, kv = pca_inputs(3, 50, nk, 3, d, device="cuda", seed=d)
        check_op(pca_native, (q.to(dtype), k.to(dtype), v.to(dtype), 3, kv),
                 lambda *a: pca_core(*a[:3], 3, a[3]), (q, k, v, kv), dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("heads, d", [(5, 16), (3, 32), (3, 16), (2, 64)])
def test_cuda_partial_head_groups(dtype, heads, d):
    """A CTA takes up to 64 channels of heads: head counts that leave the last group partial."""
    qkv = randn(9, 20, 3 * heads * d, device="cuda", seed=heads)
    check_op(tsa_native, (qkv.to(dtype), heads), tsa_core, (qkv, heads), dtype)
    sqkv, table = ssa_inputs(1, 2, 2, 8, heads, d, device="cuda", seed=heads)
    check_op(ssa_native, (sqkv.to(dtype), heads, 8, 4, table.float()),
             lambda q, tb: ssa_core(q, heads, 8, 4, tb), (sqkv, table), dtype)
    q, k, v, kv = pca_inputs(3, 70, 40, heads, d, device="cuda", seed=heads)
    check_op(pca_native, (q.to(dtype), k.to(dtype), v.to(dtype), heads, kv),
             lambda *a: pca_core(*a[:3], heads, a[3]), (q, k, v, kv), dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_graph_capture_and_replay(dtype):
    """All three ops captured in one CUDA graph (no host sync, current stream); a replay on new
    input values equals eager calls."""
    ops = torch.ops.priormotion
    qkv = randn(64, 20, 192, device="cuda").to(dtype)
    sqkv, table = ssa_inputs(1, 2, 2, 8, 4, 16, device="cuda")
    sqkv, table = sqkv.to(dtype), table.float()
    q, k, v, kv = pca_inputs(3, 100, 30, 4, 16, device="cuda")
    q, k, v = q.to(dtype), k.to(dtype), v.to(dtype)

    def f():
        return (ops.window_attention_tsa(qkv, 4), ops.window_attention_ssa(sqkv, 4, 8, 4, table),
                ops.window_attention_pca(q, k, v, 4, kv))

    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        f()  # warm-up outside the capture
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = f()
    for i, t in enumerate((qkv, sqkv, table, q, k, v)):
        t.copy_(randn(*t.shape, device="cuda", seed=100 + i))
    kv.copy_(kv.roll(1, dims=0))  # another sample lacks valid keys now
    graph.replay()
    torch.cuda.synchronize()
    for got, want in zip(captured, f()):
        assert torch.equal(got, want)


@pytest.mark.cuda
def test_cuda_device_checks():
    z = lambda *shape, **kw: torch.zeros(*shape, device="cuda", **kw)  # noqa: E731
    cases = [
        (lambda: tsa_native(z(4, 20, 190), 4), r"got \[4, 20, 190\] Float on cuda:0"),
        (lambda: tsa_native(z(4, 20, 192, dtype=torch.float64), 4), r"qkv must be float32"),
        (lambda: tsa_native(z(4, 20, 192), 0), r"heads must be >= 1"),
        (lambda: ssa_native(z(1, 6, 8, 192), 4, 4, 0, z(49, 4)),
         r"grid H x W must be multiples of window=4"),
        (lambda: ssa_native(z(1, 8, 8, 192), 4, 4, 4, z(49, 4)), r"shift must be in \[0, window=4\)"),
        (lambda: ssa_native(z(1, 8, 8, 192), 4, 4, 0, torch.zeros(49, 4)),
         r"rel_bias_table must be on qkv's device \(cuda:0\)"),
        (lambda: pca_native(z(2, 10, 64), torch.zeros(2, 6, 64), z(2, 6, 64), 4,
                            z(2, 6, dtype=torch.bool)), r"q, k and v must be on one device"),
        (lambda: pca_native(z(2, 10, 64), z(2, 6, 64), z(2, 6, 64), 4,
                            torch.zeros(2, 6, dtype=torch.bool)),
         r"key_valid must be on q's device \(cuda:0\)"),
        (lambda: pca_native(z(2, 10, 64), z(2, 6, 64), z(2, 6, 64), 4, z(2, 6)),
         r"key_valid must be .* bool"),
    ]
    for call, match in cases:
        with pytest.raises(RuntimeError, match=match):
            call()


# --------------------------------------------------------------------------------------------
# Dispatcher, compile, the Python wrapper
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_opcheck(device):
    ops = torch.ops.priormotion
    dtypes = DTYPES if device == "cuda" else (torch.float32, torch.bfloat16)
    for dtype in dtypes:
        torch.library.opcheck(ops.window_attention_tsa,
                              (randn(3, 20, 192, device=device).to(dtype), 4))
        qkv, table = ssa_inputs(1, 2, 2, 4, 4, 16, device=device)
        torch.library.opcheck(ops.window_attention_ssa, (qkv.to(dtype), 4, 4, 2, table.float()))
        q, k, v, kv = pca_inputs(2, 33, 7, 4, 16, device=device)
        torch.library.opcheck(ops.window_attention_pca,
                              (q.to(dtype), k.to(dtype), v.to(dtype), 4, kv))
    torch.library.opcheck(ops.window_attention_tsa, (randn(2, 5, 24, device=device).float(), 2))


@pytest.mark.parametrize("device", DEVICES)
def test_works_under_compile(device):
    ops = torch.ops.priormotion
    qkv = randn(4, 20, 192, device=device).float()
    ssa_qkv, table = ssa_inputs(1, 2, 2, 8, 4, 16, device=device)
    q, k, v, kv = pca_inputs(2, 30, 8, 4, 16, device=device)
    q, k, v, ssa_qkv, table = q.float(), k.float(), v.float(), ssa_qkv.float(), table.float()

    def f(qkv, ssa_qkv, table, q, k, v, kv):
        return (ops.window_attention_tsa(qkv, 4),
                ops.window_attention_ssa(ssa_qkv, 4, 8, 4, table),
                ops.window_attention_pca(q, k, v, 4, kv))

    # CPU: the eager backend (no C++ compiler needed); CUDA: inductor, the default.
    backend = "inductor" if device == "cuda" else "eager"
    got = torch.compile(f, fullgraph=True, backend=backend)(qkv, ssa_qkv, table, q, k, v, kv)
    want = f(qkv, ssa_qkv, table, q, k, v, kv)
    for a, b in zip(got, want):
        assert torch.equal(a, b)


def test_backends_and_autograd_guard():
    qkv = randn(2, 20, 192).float()
    ref = window_attention_tsa(qkv, 4, backend="reference")
    assert torch.equal(ref, A.temporal_self_attention(qkv, 4))
    assert torch.allclose(window_attention_tsa(qkv, 4), ref, atol=1e-5)
    assert window_attention_tsa(qkv.double(), 4).dtype == torch.float64  # auto: the reference
    with pytest.raises(RuntimeError, match="qkv must be float32, bfloat16 or float16"):
        window_attention_tsa(qkv.double(), 4, backend="native")
    x = qkv.clone().requires_grad_()
    with pytest.raises(RuntimeError, match="inference-only.*backend='reference'"):
        window_attention_tsa(x, 4)
    window_attention_tsa(x, 4, backend="reference").sum().backward()  # trains through the core
    assert x.grad is not None
    with torch.no_grad():
        window_attention_tsa(x, 4)  # no graph is recorded: fine
    with pytest.raises(ValueError, match="backend must be one of"):
        window_attention_tsa(qkv, 4, backend="fast")


# The AVX2 engine's condition (common/avx2_vec.h: supported()), less ATen's capability, which the
# fresh processes set themselves.
AVX2_SKIP = pytest.mark.skipif(not {"avx2", "fma", "f16c"} <= cpu_flags(),
                               reason="the CPU lacks AVX2/FMA/F16C: no AVX2 engine to test")


@pytest.mark.parametrize("env", [{"ATEN_CPU_CAPABILITY": "default"},
                                 pytest.param({"ATEN_CPU_CAPABILITY": "avx2"}, marks=AVX2_SKIP),
                                 {"PRIORMOTION_NO_AMX": "1"}],
                         ids=["portable", "avx2", "avx512_bf16_without_amx"])
def test_other_engines_match_reference(env):
    """ATEN_CPU_CAPABILITY=default selects the plain C++ engine, =avx2 the AVX2 engine (on an
    AVX-512 machine too); PRIORMOTION_NO_AMX=1 keeps bf16 on the AVX-512 engine where AMX would run
    (>= 32 keys). All are read once: a fresh process, which checks that ATen took the capability."""
    want = env.get("ATEN_CPU_CAPABILITY")
    code = textwrap.dedent("""
        import torch
        want = %r
        assert want is None or torch.backends.cpu.get_cpu_capability() == want.upper()
        from priormotion_rt.models import attention as A
        from priormotion_rt.ops.window_attention import (window_attention_pca,
            window_attention_ssa, window_attention_tsa)
        torch.manual_seed(0)
        def err(a, b): return (a.double() - b.double()).abs().max().item()
        for dt, tol in ((torch.float32, 2e-5), (torch.bfloat16, 0.05), (torch.float16, 0.01)):
            qkv = torch.randn(3, 7, 96)
            assert err(window_attention_tsa(qkv.to(dt), 2, backend="native"),
                       A.temporal_self_attention(qkv.double(), 2)) < tol
            x, tb = torch.randn(1, 16, 24, 96), torch.randn(225, 2)
            assert err(window_attention_ssa(x.to(dt), 2, 8, 3, tb, backend="native"),
                       A.window_attention_ssa(x.double(), 2, 8, 3, tb.double())) < tol
            q, k, v = torch.randn(2, 70, 32), torch.randn(2, 40, 32), torch.randn(2, 40, 32)
            kv = torch.rand(2, 40) < 0.9
            kv[1] = False
            assert err(window_attention_pca(q.to(dt), k.to(dt), v.to(dt), 2, kv, backend="native"),
                       A.cross_attention_pca(q.double(), k.double(), v.double(), 2, kv)) < tol
        print("ok")
    """) % want
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=dict(os.environ, **env),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


# --------------------------------------------------------------------------------------------
# The AVX2 engine against the portable one: shapes that leave tails of its 8-lane blocks (queries
# in lanes, blocks of 32 queries, 8 x 8 transposes of 8-channel groups), and NaN / Inf
# --------------------------------------------------------------------------------------------
AWKWARD_TSA = [(3, 1, 2, 5), (2, 7, 3, 3), (2, 9, 1, 13), (2, 33, 2, 8), (1, 20, 4, 16),
               (1, 65, 1, 1), (2, 40, 1, 24)]  # (n, t, heads, d): t = queries = keys
AWKWARD_SSA = [(3, 1, 2, 5), (5, 2, 1, 12), (8, 4, 2, 16), (6, 0, 3, 7)]  # window, shift, heads, d
AWKWARD_PCA = [(3, 1, 1, 1, 8), (3, 45, 13, 2, 5), (3, 70, 40, 2, 16), (3, 257, 9, 1, 3)]
#               (b, nq, nk, heads, d); sample 1 has no valid key, sample 2 all valid


def awkward_cases():
    """[(op, op args, core, float64 core args)] in float64 (the op args are cast per dtype). The
    last three (one per op) hold NaN / Inf: in q (poisons that query's row of its head), in a valid
    key's k (+-Inf scores: NaN rows where +Inf, weight 0 where -Inf), in v (that channel of every
    query), -Inf in SSA's bias table (weight 0), and in masked PCA keys (never read: the core gets
    them as zeros)."""
    cases = []
    for n, t, heads, d in AWKWARD_TSA:
        qkv = randn(n, t, 3 * heads * d, seed=100 + t * d)
        cases.append((tsa_native, (qkv, heads), tsa_core, (qkv, heads)))
    for window, shift, heads, d in AWKWARD_SSA:
        qkv, table = ssa_inputs(1, 2, 2, window, heads, d, seed=200 + window)
        core = lambda q, tb, h=heads, w=window, s=shift: ssa_core(q, h, w, s, tb)  # noqa: E731
        cases.append((ssa_native, (qkv, heads, window, shift, table), core, (qkv, table)))
    for b, nq, nk, heads, d in AWKWARD_PCA:
        q, k, v, kv = pca_inputs(b, nq, nk, heads, d, seed=300 + nq)
        core = lambda q, k, v, kv, h=heads: pca_core(q, k, v, h, kv)  # noqa: E731
        cases.append((pca_native, (q, k, v, heads, kv), core, (q, k, v, kv)))
    heads, d, c = 2, 5, 10
    qkv = randn(2, 11, 3 * c, seed=400)
    qkv[0, 3, 1] = float("nan")               # q: sequence 0, token 3, head 0
    qkv[1, 2, c + d] = float("inf")           # k: sequence 1, token 2, head 1, channel 0
    qkv[0, 6, 2 * c + d + 2] = float("nan")   # v: sequence 0, token 6, head 1, channel 2
    qkv[1, 4, 2 * c + 1] = -float("inf")      # v: sequence 1, token 4, head 0, channel 1
    cases.append((tsa_native, (qkv, heads), tsa_core, (qkv, heads)))
    qkv, table = ssa_inputs(1, 2, 2, 5, 2, 6, seed=401)
    qkv[0, 1, 3, 2] = float("nan")            # q of one token, head 0
    # v of one token, head 1, channel 0, in a window of one region: the core's masked P V would
    # multiply it by 0 (NaN) for the other regions' queries, which the kernels never pair with it
    qkv[0, 3, 4, 2 * 12 + 6] = float("inf")
    table[0, 0] = -float("inf")               # head 0, offset (-4, -4)
    core = lambda q, tb: ssa_core(q, 2, 5, 2, tb)  # noqa: E731
    cases.append((ssa_native, (qkv, 2, 5, 2, table), core, (qkv, table)))
    q, k, v, kv = pca_inputs(3, 21, 11, 2, 6, seed=402)
    kv[0, :3] = torch.tensor([True, False, False])
    qk, vk = k.clone(), v.clone()
    k[0, 1, 4], v[0, 2, 7] = float("nan"), float("inf")  # masked keys of sample 0
    qk[0, 1, 4] = vk[0, 2, 7] = 0.0
    q[2, 5, 6] = float("nan")                 # sample 2, query 5, head 1
    k[2, 3, 0] = qk[2, 3, 0] = float("inf")   # sample 2, valid key 3, head 0, channel 0
    core = lambda q, k, v, kv: pca_core(q, k, v, 2, kv)  # noqa: E731
    cases.append((pca_native, (q, k, v, 2, kv), core, (q, qk, vk, kv)))
    return cases


def awkward_outputs(path):
    """Every awkward case in every dtype through the native op of this process's engine."""
    outs = []
    for op, args, _, _ in awkward_cases():
        for dtype in DTYPES:
            a = [x.to(dtype) if torch.is_tensor(x) and x.is_floating_point() else x for x in args]
            if op is ssa_native:
                a[4] = args[4].float()
            outs.append(op(*a))
    torch.save(outs, path)


def check_nonfinite(out, core, args, dtype):
    """check() where the oracle itself has NaN / Inf: the same NaN, +Inf and -Inf elements, and
    the finite ones within check()'s bound (taken over the finite elements)."""
    def cast(dt):
        return [a.to(dt) if torch.is_tensor(a) and a.is_floating_point() else a for a in args]
    ref = core(*cast(torch.float64))
    got = out.double()
    for pred in (torch.isnan, torch.isposinf, torch.isneginf):
        assert torch.equal(pred(got), pred(ref)), pred.__name__
    fin = ref.isfinite()
    err = (got[fin] - ref[fin]).abs().max().item()
    big = max(ref[fin].abs().max().item(), 1.0)
    if dtype == torch.float32:
        bound = TOL[dtype]["atol"] + TOL[dtype]["rtol"] * big
    else:
        low = core(*cast(dtype)).double()
        ref_err = (low[fin] - ref[fin]).abs().max().item()
        bound = TOL[dtype]["factor"] * ref_err + TOL[dtype]["floor"] * big
    assert err <= bound, f"max error {err:.3g} > bound {bound:.3g}"
    return bound


@AVX2_SKIP
def test_avx2_engine_matches_portable(tmp_path):
    """The AVX2 engine (ATEN_CPU_CAPABILITY=avx2) and the portable one (=default), each in a fresh
    process, on the awkward cases in every dtype: both within the tolerance of the float64 core,
    and of each other (float32: within the tolerance itself; bf16/fp16: 2x it, as the CUDA/CPU
    comparison of check_op: both outputs are rounded once from slightly different float32 sums);
    NaN and Inf in the same elements as the portable engine and the core."""
    outs = {}
    for cap in ("default", "avx2"):
        path = tmp_path / f"{cap}.pt"
        run_under_capability(cap, f"""
            import test_window_attention as t
            t.awkward_outputs({str(path)!r})
            print("ok")
        """)
        outs[cap] = torch.load(path)
    i = 0
    for n_case, (_, _, core, core_args) in enumerate(awkward_cases()):
        nonfinite = not all(torch.isfinite(a).all() for a in core_args
                            if torch.is_tensor(a) and a.is_floating_point())
        for dtype in DTYPES:
            avx2, portable = outs["avx2"][i], outs["default"][i]
            i += 1
            what = f"case {n_case}, {dtype}"
            assert avx2.dtype == dtype and avx2.shape == portable.shape, what
            if nonfinite:
                bound = check_nonfinite(avx2, core, core_args, dtype)
                check_nonfinite(portable, core, core_args, dtype)
                fin = portable.isfinite()
                a, p = avx2[fin].double(), portable[fin].double()
            else:
                bound = check(avx2, core, core_args, dtype)
                check(portable, core, core_args, dtype)
                a, p = avx2.double(), portable.double()
            diff = (a - p).abs().max().item() if a.numel() else 0.0
            limit = bound if dtype == torch.float32 else 2 * bound
            assert diff <= limit, f"{what}: AVX2 vs portable {diff:.3g} > {limit:.3g}"
    assert i == len(outs["avx2"])


# --------------------------------------------------------------------------------------------
# Bad input: every check, by its message
# --------------------------------------------------------------------------------------------
def _tsa(qkv=None, heads=4):
    return window_attention_tsa(randn(2, 5, 192).float() if qkv is None else qkv, heads,
                                backend="native")


@pytest.mark.parametrize("call, match", [
    (lambda: _tsa(heads=0), r"heads must be >= 1, got 0"),
    (lambda: _tsa(torch.zeros(2, 192)), r"qkv must be \(N, T, 3\*C\) with C divisible by heads=4"),
    (lambda: _tsa(torch.zeros(4, 20, 190)), r"got \[4, 20, 190\] Float on cpu"),
    (lambda: _tsa(torch.zeros(4, 20, 3 * 30)), r"C divisible by heads=4, got \[4, 20, 90\]"),
    (lambda: _tsa(torch.zeros(4, 20, 6), heads=4), r"qkv must be \(N, T, 3\*C\)"),
    (lambda: _tsa(torch.zeros(4, 20, 192, dtype=torch.int32)), r"qkv must be float32, bfloat16"),
])
def test_tsa_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


def _ssa(qkv=None, heads=4, window=4, shift=0, table=None):
    qkv = randn(1, 8, 8, 192).float() if qkv is None else qkv
    table = torch.zeros((2 * window - 1) ** 2, heads) if table is None else table
    return window_attention_ssa(qkv, heads, window, shift, table, backend="native")


@pytest.mark.parametrize("call, match", [
    (lambda: _ssa(heads=0), r"heads must be >= 1"),
    (lambda: _ssa(torch.zeros(8, 8, 192)), r"qkv must be \(B, H, W, 3\*C\) channels-last"),
    (lambda: _ssa(torch.zeros(1, 8, 8, 190)), r"C divisible by heads=4, got \[1, 8, 8, 190\]"),
    (lambda: _ssa(torch.zeros(1, 8, 8, 192).double()), r"qkv must be float32, bfloat16"),
    (lambda: _ssa(window=0, table=torch.zeros(1, 4)), r"window must be >= 1, got 0"),
    (lambda: _ssa(shift=-1), r"shift must be in \[0, window=4\), got -1"),
    (lambda: _ssa(shift=4), r"shift must be in \[0, window=4\), got 4"),
    (lambda: _ssa(torch.zeros(1, 6, 8, 192)), r"grid H x W must be multiples of window=4"),
    (lambda: _ssa(table=torch.zeros(49, 3)),
     r"rel_bias_table must be \(\(2\*window-1\)\^2, heads\) = \(49, 4\)"),
    (lambda: _ssa(table=torch.zeros(49)), r"rel_bias_table must be"),
    (lambda: _ssa(table=torch.zeros(49, 4, dtype=torch.float64)),
     r"rel_bias_table must be float32 or qkv's dtype \(Float\)"),
    (lambda: _ssa(table=torch.zeros(49, 4, dtype=torch.bfloat16)),
     r"rel_bias_table must be float32 or qkv's dtype"),
])
def test_ssa_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


def _pca(q=None, k=None, v=None, heads=4, kv=None):
    q = randn(2, 10, 64).float() if q is None else q
    k = randn(2, 6, 64).float() if k is None else k
    v = randn(2, 6, 64).float() if v is None else v
    kv = torch.ones(2, 6, dtype=torch.bool) if kv is None else kv
    return window_attention_pca(q, k, v, heads, kv, backend="native")


@pytest.mark.parametrize("call, match", [
    (lambda: _pca(heads=-1), r"heads must be >= 1"),
    (lambda: _pca(q=torch.zeros(10, 64)), r"q must be \(B, Nq, C\) with C divisible by heads=4"),
    (lambda: _pca(q=torch.zeros(2, 10, 62)), r"q must be .*got \[2, 10, 62\] Float on cpu"),
    (lambda: _pca(q=torch.zeros(2, 10, 64, dtype=torch.int64)), r"q must be float32, bfloat16"),
    (lambda: _pca(k=torch.zeros(3, 6, 64)), r"k must be \(B, Nk, C\) = \(2, Nk, 64\)"),
    (lambda: _pca(k=torch.zeros(2, 6, 32)), r"k must be \(B, Nk, C\)"),
    (lambda: _pca(v=torch.zeros(2, 5, 64)), r"v must be \(B, Nk, C\) like k"),
    (lambda: _pca(v=torch.zeros(2, 6, 64).half()), r"q, k and v must share one dtype"),
    (lambda: _pca(kv=torch.ones(2, 5, dtype=torch.bool)),
     r"key_valid must be \(B, Nk\) = \(2, 6\) bool"),
    (lambda: _pca(kv=torch.ones(2, 6)), r"key_valid must be .* bool, got \[2, 6\] Float"),
])
def test_pca_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()
