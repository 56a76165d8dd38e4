# SPDX-License-Identifier: Apache-2.0
"""PackedConv's Hopper route (engine/conv3x3_wgmma.h: act(conv3x3(x) + bias (+ add)) by a wgmma
implicit GEMM, float32 sums rounded once) through its test hook `_C._conv3x3_wgmma_cuda`: every
instantiated (C_in, C_out) against conv3x3_fused's float64 reference (the same semantics), within
the dtype's table and twice plain PyTorch's error in the same precision; batches and non-square
grids; NaN kept local; the calls it declines (None: PackedConv then runs cuDNN); a CUDA graph.
Needs an sm_90 GPU and a build with an sm_90a target; elsewhere the cases skip and say why."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops import conv3x3_fused_reference

from conftest import capture_cuda_graph

CL = torch.channels_last
TOL = {torch.bfloat16: 1e-2, torch.float16: 2e-3}
SHAPES = [(192, 192), (128, 192), (32, 192), (96, 96), (128, 96), (128, 64)]


def _hook():
    return getattr(_native._C, "_conv3x3_wgmma_cuda", None)


def _route_runs() -> bool:
    hook = _hook()
    if hook is None or not torch.cuda.is_available():
        return False
    x = torch.zeros(1, 96, 8, 8, device="cuda", dtype=torch.half).contiguous(memory_format=CL)
    w = torch.zeros(96, 96, 3, 3, device="cuda", dtype=torch.half)
    return hook(x, w, None, None, False) is not None


pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
              pytest.mark.skipif(torch.cuda.is_available() and not _route_runs(),
                                 reason="the wgmma route does not run here (needs an sm_90 GPU and a "
                                        "build with PRIORMOTION_CUDA_ARCHS including 90a)")]


def _case(b, cin, cout, h, w, dtype, seed=0, bias=True, add=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, cin, h, w, generator=g)
    wt = torch.randn(cout, cin, 3, 3, generator=g) / (3 * cin ** 0.5)
    bs = torch.randn(cout, generator=g) * 0.1 if bias else None
    ad = torch.randn(b, cout, h, w, generator=g) if add else None
    cast = lambda t: None if t is None else t.to("cuda", dtype).contiguous(memory_format=CL)  # noqa: E731
    return cast(x), cast(wt), None if bs is None else bs.to("cuda"), cast(ad)


def _check(out, x, wt, bias, add, relu):
    exact = conv3x3_fused_reference(x.double(), wt.double(), bias, None if add is None else add.double(), relu)
    assert out.shape == exact.shape and out.dtype == x.dtype and out.is_contiguous(memory_format=CL)
    scale = exact.abs().max().clamp_min(1e-30)
    err = ((out.double() - exact).abs().max() / scale).item()
    with torch.backends.cudnn.flags(allow_tf32=False):
        y = F.conv2d(x, wt, None if bias is None else bias.to(x.dtype), padding=1)
        y = y + add if add is not None else y
        plain = torch.relu(y) if relu else y
    ref_err = ((plain.double() - exact).abs().max() / scale).item()
    assert err <= max(TOL[x.dtype], 2 * ref_err), (err, ref_err)


@pytest.fixture(params=["1", "2", "4"], ids=lambda v: f"cluster{v}")
def cluster(request, monkeypatch):
    """The weight taps shared by 1 (the single-CTA kernel), 2 or 4 CTAs (multicast)."""
    monkeypatch.setenv("PRIORMOTION_CONV_WGMMA_CLUSTER", request.param)
    return int(request.param)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
@pytest.mark.parametrize("cin,cout", SHAPES)
def test_matches_float64(cin, cout, dtype, cluster):
    x, wt, bias, add = _case(1, cin, cout, 64, 64, dtype, seed=cin + cout, add=cin == cout)
    out = _hook()(x, wt, bias, add, True)
    _check(out, x, wt, bias, add, True)


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("bias,add", [(False, False), (True, False), (True, True), (False, True)])
def test_epilogue_variants(relu, bias, add):
    x, wt, b, a = _case(1, 192, 192, 16, 32, torch.float16, seed=7, bias=bias, add=add)
    _check(_hook()(x, wt, b, a, relu), x, wt, b, a, relu)


@pytest.mark.parametrize("b,h,w", [(2, 64, 64), (3, 8, 8), (1, 32, 48), (2, 8, 72), (1, 8, 24)])
def test_batches_and_grids(b, h, w, cluster):
    """Tile counts 3 and 6 are not multiples of 4 (nor 3 of 2): those take the single-CTA kernel."""
    x, wt, bias, add = _case(b, 96, 96, h, w, torch.float16, seed=b * h + w, add=True)
    _check(_hook()(x, wt, bias, add, True), x, wt, bias, add, True)


def test_nan_stays_local(cluster):
    """A NaN input pixel reaches exactly its 3x3 neighbourhood's outputs (ReLU keeps NaN, as
    torch.relu); every other output is finite."""
    x, wt, bias, _ = _case(1, 96, 96, 16, 16, torch.float16, seed=3)
    x[0, 5, 9, 4] = float("nan")
    out = _hook()(x, wt, bias, None, True)
    nan = out.isnan().any(1)[0].cpu()
    want = torch.zeros(16, 16, dtype=torch.bool)
    want[8:11, 3:6] = True
    assert torch.equal(nan, want)


def test_declined_calls_return_none():
    """Calls the route does not take: PackedConv then runs cuDNN (None, nothing launched)."""
    hook = _hook()
    x, wt, bias, _ = _case(1, 96, 96, 16, 16, torch.float16)
    assert hook(x[:, :, :12], wt, bias, None, True) is None          # H not a multiple of 8
    assert hook(x.contiguous(), wt, bias, None, True) is None        # NCHW, not channels-last
    x64, w64, b64, _ = _case(1, 64, 64, 16, 16, torch.float16)
    assert hook(x64, w64, b64, None, True) is None                   # (64, 64): no kernel
    xf, wf = x.float(), wt.float()
    assert hook(xf, wf, bias, None, True) is None                    # float32: no kernel
    bad_add = torch.zeros(1, 96, 8, 8, device="cuda", dtype=torch.half)
    assert hook(x, wt, bias, bad_add, True) is None                  # add of another shape
    with pytest.raises(RuntimeError, match="weight must"):
        hook(x, wt[:, :, :2], bias, None, True)


def test_cuda_graph_replays_equal_eager(cluster):
    x, wt, bias, add = _case(1, 192, 192, 64, 64, torch.float16, seed=11, add=True)
    hook = _hook()
    eager = hook(x, wt, bias, add, True)
    graph, out = capture_cuda_graph(lambda: hook(x, wt, bias, add, True))
    for _ in range(2):
        graph.replay()
        torch.cuda.synchronize()
        assert torch.equal(out, eager)


def test_cluster_sizes_give_the_same_bits(monkeypatch):
    """Multicast changes where the weight taps come from, not the order of the MMAs: the single-CTA
    kernel and the 2- and 4-CTA clusters write the same bits."""
    x, wt, bias, add = _case(2, 192, 192, 32, 32, torch.float16, seed=21, add=True)
    outs = []
    for cs in "124":
        monkeypatch.setenv("PRIORMOTION_CONV_WGMMA_CLUSTER", cs)
        outs.append(_hook()(x, wt, bias, add, True))
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


@pytest.mark.parametrize("cs", ["1", "2"])
@pytest.mark.parametrize("layout", ["sw128", "sw128b"])
@pytest.mark.parametrize("cin,cout", [(192, 192), (96, 96), (32, 192)])
def test_swizzled_layouts_match_float64(cin, cout, layout, cs, monkeypatch):
    """$PRIORMOTION_CONV_WGMMA_LAYOUT=sw128 / sw128b (fp16): the operands 128-byte swizzled, the
    halo descriptor's base offset 0 or dx (the two readings of PTX's base-offset field; the
    session that first runs this keeps the one that passes), one CTA or a 2-CTA cluster; C_in 96
    and 32 leave the last 64-channel block half used."""
    monkeypatch.setenv("PRIORMOTION_CONV_WGMMA_LAYOUT", layout)
    monkeypatch.setenv("PRIORMOTION_CONV_WGMMA_CLUSTER", cs)
    x, wt, bias, add = _case(1, cin, cout, 32, 32, torch.float16, seed=cin + 5, add=cin == cout)
    _check(_hook()(x, wt, bias, add, True), x, wt, bias, add, True)
