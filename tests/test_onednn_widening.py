# SPDX-License-Identifier: Apache-2.0
"""bf16 on a CPU whose oneDNN has only float32 (csrc/common/onednn.h, "Widening").

There the frozen plans and the C++ engine run each convolution and linear as the float32 oneDNN
primitive on the bf16 operands widened (exact) and round the result to bf16 once: the arithmetic of
oneDNN's native bf16 kernels, without ATen's scalar bf16 im2col (~20x slower than float32 on an
AVX2-only CPU). PRIORMOTION_ONEDNN_WIDEN=1 takes that route on every CPU, so these tests cover it
on machines with native bf16 too; there they also compare it with the native route.
"""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.frozen import PackedConv, supports_packing
from priormotion_rt.frozen.conv import _native_packing, widens
from priormotion_rt.frozen.rvpe import PackedLinear

CPU = torch.device("cpu")
pytestmark = pytest.mark.skipif(not supports_packing(CPU, torch.float32),
                                reason="torch built without oneDNN")
NATIVE_BF16 = _native_packing(torch.bfloat16)


@pytest.fixture
def widened(monkeypatch):
    monkeypatch.setenv("PRIORMOTION_ONEDNN_WIDEN", "1")


def _conv_case(dims, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = (3, 3) if dims == 2 else (3, 3, 3)
    w = torch.randn(8, 6, *k, generator=g, dtype=torch.float64) * 0.2
    b = torch.randn(8, generator=g, dtype=torch.float64)
    x = torch.randn(2, 6, *([5] if dims == 3 else []), 9, 7, generator=g).bfloat16()
    return w, b, x


def test_widens_only_bf16_on_the_cpu(widened):
    assert widens(CPU, torch.bfloat16)
    assert not widens(CPU, torch.float32) and not widens(CPU, torch.float16)
    assert not widens(torch.device("cuda"), torch.bfloat16)
    # fp16 is no CPU precision of the runtime: oneDNN only where it runs it natively
    assert supports_packing(CPU, torch.float16) == _native_packing(torch.float16)


def test_widens_exactly_where_onednn_lacks_the_dtype(monkeypatch):
    monkeypatch.delenv("PRIORMOTION_ONEDNN_WIDEN", raising=False)
    assert widens(CPU, torch.bfloat16) == (not NATIVE_BF16)
    assert supports_packing(CPU, torch.bfloat16)  # natively or widened: never ATen's scalar path


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("with_add", [False, True])
def test_widened_conv_is_the_float32_conv_rounded_once(widened, dims, relu, with_add):
    """Bit for bit: round_bf16(act(conv_f32(x, w_bf16) + b_bf16 [+ add])) with the float32 plan's
    own oneDNN primitive on the same (bf16-valued) operands."""
    w, b, x = _conv_case(dims)
    conv = PackedConv(w, b, 1, 1, dtype=torch.bfloat16)
    assert conv.wide
    f32 = PackedConv(w.bfloat16().double(), b.bfloat16().double(), 1, 1, dtype=torch.float32)
    add = None
    if with_add:
        add = torch.randn(conv(x, relu=False).shape, generator=torch.Generator().manual_seed(3))
        add = add.bfloat16().contiguous(memory_format=conv.format)
    got = conv(x, relu=relu, add=add)
    want = f32(x.float(), relu=relu, add=None if add is None else add.float()).bfloat16()
    assert got.dtype == torch.bfloat16 and got.is_contiguous(memory_format=conv.format)
    assert torch.equal(got, want)


def test_widened_conv_is_within_bf16_rounding_of_float64(widened):
    """One rounding of a float32 sum: within one bf16 ulp (2^-8 relative) plus the float32 sum's
    own error, far inside the plain bf16 conv's (which rounds every partial product's tile)."""
    w, b, x = _conv_case(2, seed=4)
    got = PackedConv(w, b, 1, 1, dtype=torch.bfloat16)(x, relu=False).double()
    ref = F.conv2d(x.double(), w.bfloat16().double(), b.bfloat16().double(), padding=1)
    assert ((got - ref).abs() <= ref.abs() * 2.0 ** -8 + 1e-5).all()


# the binary post-op has no activation: the TSA's proj and fc2 use it alone
@pytest.mark.parametrize("act, with_add", [("none", False), ("gelu", False), ("none", True)])
def test_widened_linear_is_the_float32_linear_rounded_once(widened, act, with_add):
    g = torch.Generator().manual_seed(5)
    lin = torch.nn.Linear(64, 128)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(128, 64, generator=g) * 0.1)
    x = torch.randn(37, 64, generator=g).bfloat16()
    add = torch.randn(37, 128, generator=g).bfloat16() if with_add else None
    ours = PackedLinear(lin, torch.bfloat16, CPU)
    assert ours.wide
    ref_lin = torch.nn.Linear(64, 128)
    with torch.no_grad():
        ref_lin.weight.copy_(lin.weight.bfloat16().float())
        ref_lin.bias.copy_(lin.bias.bfloat16().float())
    f32 = PackedLinear(ref_lin, torch.float32, CPU)
    got = ours(x, act, add)
    want = f32(x.float(), act, None if add is None else add.float()).bfloat16()
    assert got.dtype == torch.bfloat16 and torch.equal(got, want)


@pytest.mark.skipif(not NATIVE_BF16, reason="this CPU's oneDNN has no native bf16 to compare with")
def test_widened_conv_agrees_with_the_native_bf16_conv(monkeypatch):
    """Where both routes exist they differ only by the float32 summation order: a bf16 ulp or two
    where a sum lands next to a rounding boundary."""
    w, b, x = _conv_case(2, seed=6)
    monkeypatch.delenv("PRIORMOTION_ONEDNN_WIDEN", raising=False)
    native = PackedConv(w, b, 1, 1, dtype=torch.bfloat16)
    assert not native.wide
    monkeypatch.setenv("PRIORMOTION_ONEDNN_WIDEN", "1")
    wide = PackedConv(w, b, 1, 1, dtype=torch.bfloat16)
    a, c = native(x).double(), wide(x).double()
    assert ((a - c).abs() <= a.abs() * 2.0 ** -7 + 1e-5).all()


@pytest.mark.skipif(not _native.available(), reason="extension not built")
def test_sgru_rollout_widened_is_as_exact_as_the_bf16_reference(widened):
    """The SGRU op's oneDNN convolutions (its z terms with bias, its steps with the add post-op)
    widened: 3 steps within twice the plain bf16 reference's error of float64."""
    from priormotion_rt.ops.sgru_step import sgru_rollout, sgru_rollout_reference
    g = torch.Generator().manual_seed(7)
    b, hid, lat, h, w = 1, 16, 8, 12, 10
    z = torch.randn(b, lat, h, w, generator=g)
    h0 = torch.randn(b, hid, h, w, generator=g)
    wg = torch.randn(2 * hid, lat + hid, 3, 3, generator=g) * 0.1
    bg = torch.randn(2 * hid, generator=g) * 0.1
    wc = torch.randn(hid, lat + hid, 3, 3, generator=g) * 0.1
    bc = torch.randn(hid, generator=g) * 0.1
    args = [t.bfloat16() for t in (z, h0, wg, bg, wc, bc)]
    truth = sgru_rollout_reference(*[t.double() for t in args], steps=3)
    base = sgru_rollout_reference(*args, steps=3)
    cl = [t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t for t in args]
    got = sgru_rollout(*cl, steps=3, backend="native")
    assert got.dtype == torch.bfloat16
    err, err_ref = ((t.double() - truth).abs().max().item() for t in (got, base))
    assert err <= 2 * err_ref + 1e-3, (err, err_ref)
