# SPDX-License-Identifier: Apache-2.0
"""conv3x3_fused (act(conv3x3(x) + bias + add), rounded once): the op against its float64 reference
on the CPU (the composite) and on CUDA (the implicit-GEMM kernel in every tile configuration, and
the composite for the shapes it does not take), within the dtype's table and within twice the
error of plain PyTorch in the same precision; NaN and inf, strided and NCHW inputs, a CUDA graph,
opcheck and bad input."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops import conv3x3_fused, conv3x3_fused_reference

from conftest import DEVICES, capture_cuda_graph

needs_op = pytest.mark.skipif(not _native.available()
                              or not hasattr(torch.ops.priormotion, "conv3x3_fused"),
                              reason="extension without conv3x3_fused (priormotion::conv3x3_fused is "
                                     "not registered: rebuild it with csrc/ops/conv3x3_fused)")
pytestmark = needs_op

SCHEMA = ("priormotion::conv3x3_fused(Tensor x, Tensor weight, Tensor? bias=None, Tensor? add=None, "
          "bool relu=False) -> Tensor")
# Max |error| against float64 relative to the output's max |value|, per dtype. Low precision: also
# at most twice plain PyTorch's error in the same dtype (see _check).
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}
CL = torch.channels_last
HAS_CUDA = torch.cuda.is_available()


def _case(b, cin, cout, h, w, dtype, device, seed=0, bias=True, add=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, cin, h, w, generator=g)
    wt = torch.randn(cout, cin, 3, 3, generator=g) / (3 * cin ** 0.5)
    bs = torch.randn(cout, generator=g) * 0.1 if bias else None
    ad = torch.randn(b, cout, h, w, generator=g) if add else None
    cast = lambda t: None if t is None else t.to(device, dtype).contiguous(memory_format=CL)  # noqa: E731
    return cast(x), cast(wt), None if bs is None else bs.to(device), cast(ad)


def _plain(x, wt, bias, add, relu):
    """Plain PyTorch in x's dtype (cuDNN / oneDNN), the low-precision yardstick."""
    y = F.conv2d(x, wt, None if bias is None else bias.to(x.dtype), padding=1)
    if add is not None:
        y = y + add
    return torch.relu(y) if relu else y


def _check(out, x, wt, bias, add, relu):
    # The reference on float64 operands: the exact value, unrounded.
    exact = conv3x3_fused_reference(x.double(), wt.double(), bias,
                                    None if add is None else add.double(), relu)
    assert out.shape == exact.shape and out.dtype == x.dtype and out.is_contiguous(memory_format=CL)
    scale = exact.abs().max().clamp_min(1e-30)
    err = ((out.double() - exact).abs().max() / scale).item()
    bound = TOL[x.dtype]
    if x.dtype != torch.float32:
        with torch.backends.cudnn.flags(allow_tf32=False):
            ref_err = ((_plain(x, wt, bias, add, relu).double() - exact).abs().max() / scale).item()
        bound = max(bound, 2 * ref_err)
    assert err <= bound, (err, bound)


def test_reference_is_the_definition():
    x, wt, bias, add = _case(2, 5, 7, 6, 9, torch.float64, "cpu", add=True)
    want = torch.relu(F.conv2d(x, wt, bias.double(), padding=1) + add)
    assert torch.equal(conv3x3_fused_reference(x, wt, bias, add, True), want.contiguous(memory_format=CL))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("relu, bias, add", [(True, True, False), (False, False, False),
                                             (True, True, True), (False, True, True)])
@pytest.mark.parametrize("b, cin, cout, h, w", [
    (1, 32, 32, 16, 40),    # the kernel's smallest channels; a partial 32-pixel tile
    (2, 64, 64, 9, 33),     # 2 images, odd rows and width: tails of both tile axes
    (1, 96, 32, 12, 64),    # MotionNet conv8_1's channels (3 K chunks, N = 32)
    (1, 192, 192, 8, 32),   # DSpG's 192-channel body (N = 3 x 64)
    (1, 48, 40, 5, 7),      # not multiples of 32: the composite on CUDA too
])
def test_matches_float64(device, dtype, relu, bias, add, b, cin, cout, h, w):
    x, wt, bs, ad = _case(b, cin, cout, h, w, dtype, device, seed=cin + h, bias=bias, add=add)
    out = conv3x3_fused(x, wt, bs, ad, relu, backend="native")
    _check(out.cpu(), x.cpu(), wt.cpu(), None if bs is None else bs.cpu(),
           None if ad is None else ad.cpu(), relu)


@pytest.mark.parametrize("device", DEVICES)
def test_nan_inf_and_layouts(device):
    """NaN in x spreads to the 3x3 neighbourhood of its pixel (every channel), and ReLU keeps it;
    NCHW, strided and fp32-bias inputs give the channels-last result of the dense ones."""
    dtype = torch.float16 if device == "cuda" else torch.float32
    x, wt, bs, _ = _case(1, 32, 32, 8, 36, dtype, device, seed=3)
    x[0, 5, 4, 10] = float("nan")
    out = conv3x3_fused(x, wt, bs, None, True, backend="native")
    nan = out.isnan()[0].any(0)
    want = torch.zeros_like(nan)
    want[3:6, 9:12] = True
    assert torch.equal(nan, want)
    x[0, 5, 4, 10] = 0.0
    dense = conv3x3_fused(x, wt, bs, None, True, backend="native")
    assert torch.equal(conv3x3_fused(x.contiguous(), wt.contiguous(), bs, None, True, backend="native"), dense)
    wide = torch.cat([x, x], 1)[:, 32:]  # a channel slice: not channels-last dense
    assert torch.equal(conv3x3_fused(wide, wt, bs, None, True, backend="native"), dense)
    inf = x.clone()
    inf[0, 0, 0, 0] = float("inf")
    assert conv3x3_fused(inf, wt, None, None, False, backend="native").isinf().any()


@pytest.mark.parametrize("device", DEVICES)
def test_empty_batch_and_opcheck(device):
    dtype = torch.float16 if device == "cuda" else torch.float32
    x, wt, bs, _ = _case(1, 32, 32, 4, 5, dtype, device)
    assert conv3x3_fused(x[:0], wt, bs, None, True, backend="native").shape == (0, 32, 4, 5)
    if device == "cpu":  # a 0-row map (ATen's convolution alone refuses it)
        assert conv3x3_fused(x[:, :, :0], wt, bs, None, True, backend="native").shape == (1, 32, 0, 5)
    torch.library.opcheck(torch.ops.priormotion.conv3x3_fused.default, (x, wt, bs, None, True))


def test_schema():
    assert str(torch.ops.priormotion.conv3x3_fused.default._schema) == SCHEMA


@pytest.mark.parametrize("call, match", [
    (lambda x, w, b: conv3x3_fused(x[0], w, b, backend="native"), "x must be"),
    (lambda x, w, b: conv3x3_fused(x.long(), w, b, backend="native"), "x must be float32"),
    (lambda x, w, b: conv3x3_fused(x, w[:, :5], b, backend="native"), "weight must be"),
    (lambda x, w, b: conv3x3_fused(x, w[..., :2], b, backend="native"), "weight must be"),
    (lambda x, w, b: conv3x3_fused(x, w.double(), b, backend="native"), "weight must have x's dtype"),
    (lambda x, w, b: conv3x3_fused(x, w, b[:3], backend="native"), "bias must be"),
    (lambda x, w, b: conv3x3_fused(x, w, b.long(), backend="native"), "bias must be"),
    (lambda x, w, b: conv3x3_fused(x, w, b, x[:, :, :2], backend="native"), "add must be"),
    (lambda x, w, b: conv3x3_fused(x, w, b, x.double(), backend="native"), "add must be"),
])
def test_bad_inputs(call, match):
    x, wt, bs, _ = _case(1, 8, 8, 4, 5, torch.float32, "cpu")
    with pytest.raises(RuntimeError, match=match):
        call(x, wt, bs)


# ------------------------------------------------------------------------------------------------
# CUDA: the kernel's four tile configurations (tile rows 2 / 4 x N tiles 32 / 64) and a graph
# ------------------------------------------------------------------------------------------------
@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
@pytest.mark.parametrize("rows", ["2", "4"])
@pytest.mark.parametrize("bn,warp", [("default", "default"), ("32", "default"), ("default", "64"),
                                     ("default", "2rows"), ("32", "2rows")])
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("b, cin, cout, h, w", [(1, 32, 32, 7, 70), (2, 64, 128, 6, 32),
                                                (1, 128, 96, 13, 37), (1, 64, 192, 9, 40)])
def test_cuda_every_tile_configuration(monkeypatch, rows, bn, warp, dtype, b, cin, cout, h, w):
    """Tile rows 2 / 4 x N tiles of 64 channels (C_out 128, 192 by default) or 32 (the others,
    and every C_out under PRIORMOTION_CONV3X3_BN=32); 64-channel tiles computed by warps of 32
    channels of one tile row (default), 64 channels (PRIORMOTION_CONV3X3_WARP=64) or two rows
    (=2rows, with 2-row tiles one warp row)."""
    monkeypatch.setenv("PRIORMOTION_CONV3X3_ROWS", rows)
    if bn != "default":
        monkeypatch.setenv("PRIORMOTION_CONV3X3_BN", bn)
    if warp != "default":
        monkeypatch.setenv("PRIORMOTION_CONV3X3_WARP", warp)
    x, wt, bs, ad = _case(b, cin, cout, h, w, dtype, "cuda", seed=int(rows) + cout, add=True)
    out = conv3x3_fused(x, wt, bs, ad, True, backend="native")
    _check(out.cpu(), x.cpu(), wt.cpu(), bs.cpu(), ad.cpu(), True)


@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
@pytest.mark.parametrize("split", ["1", "2", "3", "4", "8"])
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("b, cin, cout, h, w, rows", [(1, 256, 64, 9, 40, "2"), (2, 384, 128, 7, 33, "4"),
                                                      (1, 64, 32, 5, 33, "2")])
def test_cuda_split_over_c_in(monkeypatch, split, dtype, b, cin, cout, h, w, rows):
    """C_in split over a cluster of 1-8 CTAs (PRIORMOTION_CONV3X3_SPLIT): within the table of float64
    and twice plain PyTorch's error, the same bits on a second run; 64 -> 32 channels has 2 chunks,
    so ranks past them add nothing."""
    monkeypatch.setenv("PRIORMOTION_CONV3X3_SPLIT", split)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_ROWS", rows)
    x, wt, bs, ad = _case(b, cin, cout, h, w, dtype, "cuda", seed=int(split) + cin, add=True)
    out = conv3x3_fused(x, wt, bs, ad, True, backend="native")
    _check(out.cpu(), x.cpu(), wt.cpu(), bs.cpu(), ad.cpu(), True)
    assert torch.equal(out, conv3x3_fused(x, wt, bs, ad, True, backend="native"))


@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
def test_cuda_auto_split_is_chosen_for_few_tiles_and_graphs_replay(monkeypatch):
    """PRIORMOTION_CONV3X3_SPLIT=auto's split (MotionNet conv5_1's shape, 768 -> 256 at 32 x 32: 64
    CTAs of 2-row tiles and 24 chunks, so a cluster of 4 on a 132-SM card) equals the forced one
    bit for bit, and replays in a CUDA graph."""
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    expected = next((s for s in (4, 2) if 64 * s <= 2 * sms), 1)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_SPLIT", "auto")
    x, wt, bs, _ = _case(1, 768, 256, 32, 32, torch.float16, "cuda", seed=5)
    auto = conv3x3_fused(x, wt, bs, None, True, backend="native")
    _check(auto.cpu(), x.cpu(), wt.cpu(), bs.cpu(), None, True)
    g, replayed = capture_cuda_graph(lambda: conv3x3_fused(x, wt, bs, None, True, backend="native"))
    g.replay()
    torch.cuda.synchronize()
    assert torch.equal(replayed, auto)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_SPLIT", str(expected))
    assert torch.equal(conv3x3_fused(x, wt, bs, None, True, backend="native"), auto)
    monkeypatch.setenv("PRIORMOTION_CONV3X3_SPLIT", "1")
    one = conv3x3_fused(x, wt, bs, None, True, backend="native")
    _check(one.cpu(), x.cpu(), wt.cpu(), bs.cpu(), None, True)


@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
def test_cuda_graph_replays_equal_eager():
    x, wt, bs, ad = _case(1, 64, 64, 32, 64, torch.float16, "cuda", add=True)
    g, out = capture_cuda_graph(lambda: conv3x3_fused(x, wt, bs, ad, True, backend="native"))
    x.mul_(0.5)
    want = conv3x3_fused(x, wt, bs, ad, True, backend="native")
    g.replay()
    torch.cuda.synchronize()
    assert torch.equal(out, want)


@pytest.mark.cuda
@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
def test_cuda_kernel_matches_the_composite_within_rounding():
    """At MotionNet conv8_1's shape (1 x 96 -> 32 at 256 x 256, fp16): the kernel and the float32
    composite differ by summation order and the final rounding only."""
    x, wt, bs, _ = _case(1, 96, 32, 256, 256, torch.float16, "cuda", seed=11)
    out = conv3x3_fused(x, wt, bs, None, True, backend="native").float()
    comp = torch.relu(F.conv2d(x.float(), wt.float(), bs, padding=1))
    assert (out - comp).abs().max() <= 2 * torch.finfo(torch.float16).eps * comp.abs().max()

