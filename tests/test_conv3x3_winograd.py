# SPDX-License-Identifier: Apache-2.0
"""conv3x3_winograd (conv3x3_fused's function by Winograd F(4x4, 3x3) on the CPU): the transform
matrices' identity in float64, the weight transform, the op against its float64 reference per dtype
(and within twice plain PyTorch's error in the half types), that the Winograd kernels really run
where they apply and the direct composite where they do not, inf/NaN falling back to the direct
path, layouts, every vector width, the engines' route rule, opcheck and bad input."""
import os

import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops import conv3x3_winograd, conv3x3_winograd_reference, conv3x3_winograd_weight

from test_conv3x3_fused import _case  # the same operands as conv3x3_fused's tests
from conftest import CPU_AVX2, CPU_AVX512, DEVICES, ISA_CAPABILITIES, cpu_flags, run_under_capability

pytestmark = pytest.mark.skipif(
    not _native.available() or not hasattr(torch.ops.priormotion, "conv3x3_winograd"),
    reason="extension without conv3x3_winograd (priormotion::conv3x3_winograd is not registered: "
           "rebuild it with csrc/ops/conv3x3_winograd)")

SCHEMA = ("priormotion::conv3x3_winograd(Tensor x, Tensor weight, Tensor? bias=None, Tensor? add=None, "
          "bool relu=False, Tensor? weight_t=None) -> Tensor")
# Max |error| against float64 relative to the output's max |value|, per dtype. float32: F(4x4)'s
# error is a few times a direct convolution's (measured 1e-6 at 32 channels, 3.8e-6 at 192 against
# 2e-7 and 1.3e-6 direct); low precision: also at most twice plain PyTorch's error in the same dtype.
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}
CL = torch.channels_last
# The kernels' own condition (winograd_isa.h: avx512_runs needs DQ and FMA on top of F/BW/VL).
WINOGRAD_AVX512 = CPU_AVX512 and {"avx512dq", "fma"} <= cpu_flags()

# F(4x4, 3x3) at the points 0, 1, -1, 1/2, -2, inf (csrc/common/winograd_f32.h).
BT = torch.tensor([[1, -1.5, -2, 1.5, 1, 0], [0, -1, 0.5, 2.5, 1, 0], [0, 1, -2.5, 0.5, 1, 0],
                   [0, -2, -1, 2, 1, 0], [0, 0.5, -1, -0.5, 1, 0], [0, 1, -1.5, -2, 1.5, 1]],
                  dtype=torch.float64)
G = torch.tensor([[1, 0, 0], [1 / 3, 1 / 3, 1 / 3], [-1 / 3, 1 / 3, -1 / 3],
                  [-16 / 15, -8 / 15, -4 / 15], [1 / 15, -2 / 15, 4 / 15], [0, 0, 1]],
                 dtype=torch.float64)
AT = torch.tensor([[1, 1, 1, 1, 1, 0], [0, 1, -1, 0.5, -2, 0], [0, 1, 1, 0.25, 4, 0],
                   [0, 1, -1, 0.125, -8, 1]], dtype=torch.float64)


def kernel_applies(cin: int, cout: int) -> bool:
    """Whether this process's CPU kernels take cin -> cout (conv3x3_winograd.h: kernel_applies)."""
    if WINOGRAD_AVX512 and cin % 16 == 0 and cout % 16 == 0:
        return True
    return CPU_AVX2 and cin % 8 == 0 and cout % 8 == 0


def _composite(x, wt, bias, add, relu):
    """The direct composite's bits (conv3x3_fused's CPU kernel is that composite)."""
    return torch.ops.priormotion.conv3x3_fused(x, wt, bias, add, relu)


def _same(a, b):
    """Equal values, NaN equal to NaN (torch.equal is False for any NaN)."""
    return torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(0.0, 1.0, -1.0),
                                                               b.nan_to_num(0.0, 1.0, -1.0))


def _error(out, x, wt, bias, add, relu):
    exact = conv3x3_winograd_reference(x.double(), wt.double(), bias,
                                       None if add is None else add.double(), relu)
    scale = exact.abs().max().clamp_min(1e-30)
    return ((out.double() - exact).abs().max() / scale).item(), exact, scale


def assert_close_to_fp64(out, x, wt, bias, add, relu):
    assert out.shape == (x.shape[0], wt.shape[0], *x.shape[2:]) and out.dtype == x.dtype
    assert out.is_contiguous(memory_format=CL)
    err, exact, scale = _error(out, x, wt, bias, add, relu)
    bound = TOL[x.dtype]
    if x.dtype != torch.float32:
        plain = F.conv2d(x, wt, None if bias is None else bias.to(x.dtype), padding=1)
        plain = plain + add if add is not None else plain
        plain = torch.relu(plain) if relu else plain
        bound = max(bound, 2 * ((plain.double() - exact).abs().max() / scale).item())
    assert err <= bound, (err, bound)


def test_schema():
    assert str(torch.ops.priormotion.conv3x3_winograd.default._schema) == SCHEMA
    assert str(torch.ops.priormotion.conv3x3_winograd_weight.default._schema) == (
        "priormotion::conv3x3_winograd_weight(Tensor weight) -> Tensor")


def test_the_matrices_are_an_exact_identity_in_float64():
    """A^T [(G g G^T) (.) (B^T d B)] A is the 3x3 correlation of every 6 x 6 tile: the matrices
    the kernels use compute the convolution exactly, so their only error is float32 rounding."""
    g = torch.Generator().manual_seed(1)
    d, filt = torch.randn(6, 6, generator=g, dtype=torch.float64), torch.randn(3, 3, generator=g,
                                                                             dtype=torch.float64)
    y = AT @ ((G @ filt @ G.T) * (BT @ d @ BT.T)) @ AT.T
    want = F.conv2d(d[None, None], filt[None, None])[0, 0]
    assert (y - want).abs().max().item() < 1e-12


def test_weight_transform_is_g_w_gt_rounded_once():
    _, wt, _, _ = _case(1, 24, 40, 4, 4, torch.float32, "cpu", seed=3)
    u = conv3x3_winograd_weight(wt)
    want = torch.einsum("ia,nkab,jb->ijkn", G, wt.double(), G).reshape(36, 24, 40).float()
    assert u.shape == (36, 24, 40) and u.dtype == torch.float32
    assert (u.double() - want.double()).abs().max().item() <= 1e-6 * want.abs().max().item()
    # From a half-type weight: of its values (widened exactly), still float32.
    assert torch.equal(conv3x3_winograd_weight(wt.bfloat16()), conv3x3_winograd_weight(wt.bfloat16().float()))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("relu, bias, add", [(True, True, False), (False, False, False),
                                             (True, True, True), (False, True, True)])
@pytest.mark.parametrize("b, cin, cout, h, w", [
    (1, 16, 16, 4, 4),      # one tile
    (2, 32, 48, 9, 13),     # 2 images, partial tiles on both axes
    (1, 64, 32, 16, 40),    # C_out < one 64-channel GEMM panel
    (1, 192, 192, 12, 20),  # DSpG's 192-channel body
    (1, 24, 40, 7, 5),      # multiples of 8 only: the AVX2 kernels on an AVX-512 CPU
    (1, 20, 12, 6, 6),      # no kernel: the direct composite
])
def test_matches_float64(device, dtype, relu, bias, add, b, cin, cout, h, w):
    x, wt, bs, ad = _case(b, cin, cout, h, w, dtype, device, seed=cin + h, bias=bias, add=add)
    out = conv3x3_winograd(x, wt, bs, ad, relu, conv3x3_winograd_weight(wt), backend="native")
    cpu = lambda t: None if t is None else t.cpu()  # noqa: E731
    assert_close_to_fp64(out.cpu(), x.cpu(), wt.cpu(), cpu(bs), cpu(ad), relu)
    if device == "cpu" and dtype == torch.float32:
        # Winograd where the kernels apply (its rounding differs from the direct sums), else the
        # composite's bits.
        direct = _composite(x, wt, bs, ad, relu)
        assert torch.equal(out, direct) != kernel_applies(cin, cout)


def test_weight_t_is_optional_and_changes_no_bit():
    x, wt, bs, ad = _case(2, 32, 32, 10, 11, torch.float32, "cpu", add=True)
    with_t = conv3x3_winograd(x, wt, bs, ad, True, conv3x3_winograd_weight(wt))
    assert torch.equal(conv3x3_winograd(x, wt, bs, ad, True), with_t)


@pytest.mark.parametrize("where", ["x_nan", "x_inf", "weight_inf", "add_nan"])
def test_non_finite_values_propagate_like_the_reference(where):
    """An inf/NaN in x would spread over whole 4 x 4 tiles in the transforms: the call falls back to
    the direct composite (the same bits), whose NaN stays in the pixel's 3 x 3 neighbourhood. A NaN
    in add is added after the transforms: it stays in its pixel."""
    x, wt, bs, ad = _case(1, 32, 32, 8, 12, torch.float32, "cpu", seed=5, add=True)
    if where == "x_nan":
        x[0, 3, 4, 6] = float("nan")
    elif where == "x_inf":
        x[0, 3, 4, 6] = float("inf")
    elif where == "weight_inf":
        wt[2, 1, 1, 1] = float("inf")
    else:
        ad[0, 7, 2, 3] = float("nan")
    out = conv3x3_winograd(x, wt, bs, ad, False)
    ref = conv3x3_winograd_reference(x.double(), wt.double(), bs, ad.double(), False)
    assert torch.equal(out.isnan(), ref.isnan()) and torch.equal(out.isinf(), ref.isinf())
    if where.startswith("x") or where == "weight_inf":
        assert _same(out, _composite(x, wt, bs, ad, False))
    if where == "x_nan":
        nan = out.isnan()[0].any(0)
        want = torch.zeros_like(nan)
        want[3:6, 5:8] = True
        assert torch.equal(nan, want)
    if where == "add_nan":
        assert out.isnan().sum() == 1
        assert kernel_applies(32, 32) != _same(out, _composite(x, wt, bs, ad, False))


def test_layouts_and_views():
    """NCHW and channel-sliced inputs give the dense channels-last result; so does a batch slice,
    image for image, where the Winograd kernels run."""
    x, wt, bs, ad = _case(2, 32, 32, 8, 9, torch.float32, "cpu", seed=7, add=True)
    u = conv3x3_winograd_weight(wt)
    dense = conv3x3_winograd(x, wt, bs, ad, True, u)
    assert torch.equal(conv3x3_winograd(x.contiguous(), wt.contiguous(), bs, ad.contiguous(), True, u), dense)
    wide = torch.cat([x, x], 1)[:, 32:]
    assert torch.equal(conv3x3_winograd(wide, wt, bs, ad, True, u), dense)
    if kernel_applies(32, 32):  # tiles are independent of the batch (a library conv's algorithm is not)
        assert torch.equal(conv3x3_winograd(x[1:], wt, bs, ad[1:], True, u), dense[1:])


@pytest.mark.parametrize("device", DEVICES)
def test_empty_inputs_and_opcheck(device):
    x, wt, bs, _ = _case(1, 32, 32, 4, 5, torch.float32, device)
    u = conv3x3_winograd_weight(wt)
    assert conv3x3_winograd(x[:0], wt, bs, None, True, u).shape == (0, 32, 4, 5)
    assert conv3x3_winograd(x[:, :, :0], wt, bs, None, True, u).shape == (1, 32, 0, 5)
    torch.library.opcheck(torch.ops.priormotion.conv3x3_winograd.default, (x, wt, bs, None, True, u))
    torch.library.opcheck(torch.ops.priormotion.conv3x3_winograd_weight.default, (wt,))


@pytest.mark.parametrize("call, match", [
    (lambda x, w, b, u: conv3x3_winograd(x[0], w, b, None, False, u), "x must be"),
    (lambda x, w, b, u: conv3x3_winograd(x.long(), w, b, None, False, u), "x must be float32"),
    (lambda x, w, b, u: conv3x3_winograd(x, w[:, :5], b, None, False, u), "weight must be"),
    (lambda x, w, b, u: conv3x3_winograd(x, w.double(), b, None, False, u), "weight must have x's dtype"),
    (lambda x, w, b, u: conv3x3_winograd(x, w, b[:3], None, False, u), "bias must be"),
    (lambda x, w, b, u: conv3x3_winograd(x, w, b, x[:, :, :2], False, u), "add must be"),
    (lambda x, w, b, u: conv3x3_winograd(x, w, b, None, False, u[:, :, :4]), "weight_t must be"),
    (lambda x, w, b, u: conv3x3_winograd(x, w, b, None, False, u.double()), "weight_t must be"),
    (lambda x, w, b, u: conv3x3_winograd(x, w, b, None, False, u + 1), "weight_t is not"),
    (lambda x, w, b, u: conv3x3_winograd(x, w.flip(0), b, None, False, u), "weight_t is not"),
    (lambda x, w, b, u: conv3x3_winograd_weight(w[..., :2]), "weight must be"),
    (lambda x, w, b, u: conv3x3_winograd_weight(w.long()), "weight must be"),
    (lambda x, w, b, u: conv3x3_winograd_weight(w * float("nan")), "inf or NaN"),
])
def test_bad_inputs(call, match):
    x, wt, bs, _ = _case(1, 16, 16, 4, 5, torch.float32, "cpu")
    with pytest.raises(RuntimeError, match=match):
        call(x, wt, bs, conv3x3_winograd_weight(wt))


def test_engine_route(monkeypatch):
    """The rule the C++ engines and the Python plans share (conv3x3_winograd.h: engine_route)."""
    route = _native._C.conv3x3_winograd_route
    monkeypatch.delenv("PRIORMOTION_CONV3X3_WINOGRAD", raising=False)
    assert route(torch.float32, 64, 64) == kernel_applies(64, 64)
    assert not route(torch.float32, 20, 12) and not route(torch.float32, 1024, 512)
    assert route(torch.float32, 512, 512) == kernel_applies(512, 512)  # the largest measured
    assert not route(torch.bfloat16, 32, 32) and not route(torch.float64, 64, 64)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_WINOGRAD", "0")
    assert not route(torch.float32, 64, 64)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_WINOGRAD", "1")
    assert route(torch.bfloat16, 32, 32) == kernel_applies(32, 32)


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width(capability):
    """The kernels in 16 lanes (AVX-512), 8 (AVX2) and none (portable: the direct composite), each
    meeting the table, with NaN falling back and the route following the width."""
    run_under_capability(capability, """
        import torch
        import test_conv3x3_winograd as t
        for dtype in (torch.float32, torch.bfloat16):
            for shape in ((2, 32, 48, 9, 13), (1, 24, 40, 7, 5), (1, 64, 64, 16, 16)):
                for relu, bias, add in ((True, True, True), (False, False, False)):
                    t.test_matches_float64("cpu", dtype, relu, bias, add, *shape)
        for where in ("x_nan", "x_inf", "add_nan"):
            t.test_non_finite_values_propagate_like_the_reference(where)
        t.test_layouts_and_views()
        assert t._native._C.conv3x3_winograd_route(torch.float32, 64, 64) == t.kernel_applies(64, 64)
        print("ok")
    """)


@pytest.mark.parametrize("b, cin, cout, h, w", [(1, 512, 512, 7, 9), (2, 384, 448, 5, 5)])
def test_output_channel_panels(b, cin, cout, h, w):
    """Layers whose transform exceeds 16 MB (C_in C_out > 340^2) split the output channels into a
    64-aligned panel per thread (448 = 256 + 192: a short last panel); more threads make more
    panels. Each split meets the table and gives the bits of every other (a panel's channels see
    the same sums in the same order)."""
    x, wt, bs, ad = _case(b, cin, cout, h, w, torch.float32, "cpu", seed=9, add=True)
    u = conv3x3_winograd_weight(wt)
    threads = torch.get_num_threads()
    outs = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            outs.append(conv3x3_winograd(x, wt, bs, ad, True, u))
    finally:
        torch.set_num_threads(threads)
    assert_close_to_fp64(outs[0], x, wt, bs, ad, True)
    assert all(torch.equal(o, outs[0]) for o in outs[1:])
