# SPDX-License-Identifier: Apache-2.0
"""layer_norm_rows against float64 (within twice the reference's own error in each dtype), its
reference, ATen's LayerNorm, NaN propagation, empty inputs, opcheck and bad input."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops import layer_norm_rows, layer_norm_rows_reference

from conftest import DEVICES

pytestmark = pytest.mark.skipif(not _native.available()
                                or not hasattr(torch.ops.priormotion, "layer_norm_rows"),
                                reason="extension without layer_norm_rows")

# Max abs error against float64 (outputs are O(1)); the bar is max(this, 2 x the reference's).
TOL = {torch.float32: 2e-6, torch.bfloat16: 2e-2, torch.float16: 2e-3}


def _case(shape, seed=0, shift=0.0):
    g = torch.Generator().manual_seed(seed)
    c = shape[-1]
    x = torch.randn(*shape, generator=g, dtype=torch.float64) * 3 + shift
    return x, torch.rand(c, generator=g, dtype=torch.float64) + 0.5, torch.randn(c, generator=g,
                                                                                 dtype=torch.float64)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("shape", [(4096, 20, 64), (4096, 64), (3, 7, 33), (5, 1), (2, 300),
                                   (37, 64), (5, 128), (3, 32)])
@pytest.mark.parametrize("weights_in_x_dtype", [False, True])
def test_matches_float64(device, dtype, shape, weights_in_x_dtype):
    x, w, b = _case(shape, shift=5.0)  # an offset mean: the centred variance matters
    truth = F.layer_norm(x, (shape[-1],), w, b, 1e-5)
    wd = dtype if weights_in_x_dtype else torch.float32
    xs, ws, bs = x.to(device, dtype), w.to(device, wd), b.to(device, wd)
    out = layer_norm_rows(xs, ws, bs, 1e-5, backend="native")
    assert out.shape == x.shape and out.dtype == dtype and out.is_contiguous()
    err = (out.double().cpu() - truth).abs().max().item()
    ref = layer_norm_rows_reference(x.to(dtype), w.to(wd), b.to(wd), 1e-5)
    ref_err = (ref.double() - truth).abs().max().item()
    assert err <= max(TOL[dtype], 2 * ref_err), (err, ref_err)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("c", [32, 64, 128])
@pytest.mark.parametrize("aligned", [True, False])
def test_cuda_row_paths(dtype, c, aligned):
    """CUDA rows of 32, 64 or 128 elements take the register kernel (several rows a warp) when x is
    16-byte aligned, else the generic warp-per-row one: each within twice the reference's error,
    with a row count that leaves the last warp part empty."""
    rows = 1000 + 3
    x, w, b = _case((rows, c), seed=c + aligned, shift=1.5)
    truth = F.layer_norm(x, (c,), w, b, 1e-5)
    flat = torch.empty(rows * c + 1, dtype=dtype, device="cuda")
    xs = (flat[:rows * c] if aligned else flat[1:]).view(rows, c)
    xs.copy_(x.to(dtype))
    out = layer_norm_rows(xs, w.float().cuda(), b.float().cuda(), 1e-5, backend="native")
    ref = layer_norm_rows_reference(x.to(dtype), w.float(), b.float(), 1e-5)
    err = (out.double().cpu() - truth).abs().max().item()
    assert err <= max(TOL[dtype], 2 * (ref.double() - truth).abs().max().item()), err


@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("c", [16, 32, 48, 128, 200, 256, 257])
def test_cpu_row_widths(dtype, c):
    """The CPU kernel's widths: unrolled (1, 2, 4, 8 vectors), the generic one (3 and 13 vectors,
    a masked last one) and ATen's fallback past 256: each within twice the reference's error."""
    x, w, b = _case((37, c), seed=c, shift=-2.0)
    truth = F.layer_norm(x, (c,), w, b, 1e-5)
    out = layer_norm_rows(x.to(dtype), w.float(), b.float(), 1e-5, backend="native")
    ref = layer_norm_rows_reference(x.to(dtype), w.float(), b.float(), 1e-5)
    err = (out.double() - truth).abs().max().item()
    assert err <= max(TOL[dtype], 2 * (ref.double() - truth).abs().max().item()), err


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous_nan_and_empty(device):
    x, w, b = _case((6, 8, 64), seed=2)
    x, w, b = x.float().to(device), w.float().to(device), b.float().to(device)
    t = x.transpose(0, 1)  # non-contiguous view: normalised like its contiguous copy
    assert torch.allclose(layer_norm_rows(t, w, b, backend="native"),
                          layer_norm_rows(t.contiguous(), w, b, backend="native"), atol=0, rtol=0)
    x[2, 3, 5] = float("nan")
    out = layer_norm_rows(x, w, b, backend="native")
    assert out[2, 3].isnan().all() and out.isnan().sum() == 64
    assert layer_norm_rows(torch.zeros(0, 64, device=device), w, b, backend="native").shape == (0, 64)


def test_opcheck():
    x, w, b = _case((5, 16), seed=3)
    torch.library.opcheck(torch.ops.priormotion.layer_norm_rows.default,
                          (x.float(), w.float(), b.float(), 1e-5))


@pytest.mark.parametrize("call, match", [
    (lambda: layer_norm_rows(torch.zeros(2, 0), torch.zeros(0), torch.zeros(0), backend="native"),
     r"x must be \(\.\.\., C\) with C >= 1"),
    (lambda: layer_norm_rows(torch.zeros(2, 4, dtype=torch.float64), torch.zeros(4), torch.zeros(4),
                             backend="native"), "x must be float32, bfloat16 or float16"),
    (lambda: layer_norm_rows(torch.zeros(2, 4), torch.zeros(5), torch.zeros(4), backend="native"),
     r"weight must be \(C,\) = \(4,\)"),
    (lambda: layer_norm_rows(torch.zeros(2, 4), torch.zeros(4), torch.zeros(4, 1), backend="native"),
     r"bias must be \(C,\)"),
    (lambda: layer_norm_rows(torch.zeros(2, 4).half(), torch.zeros(4).bfloat16(), torch.zeros(4),
                             backend="native"), "weight must be float32 or x's dtype"),
    (lambda: layer_norm_rows(torch.zeros(2, 4), torch.zeros(4), torch.zeros(4), float("nan"),
                             backend="native"), "eps must be finite and >= 0"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()
