# SPDX-License-Identifier: Apache-2.0
"""The frozen CPU plan (priormotion_rt.frozen) against the reference modules it is built from."""
import pytest
import torch
from torch import nn

from priormotion_rt.frozen import FrozenMotionNet, PackedConv, fold_batchnorm, supports_packing
from priormotion_rt.models import MotionNet

from conftest import randomise_bn

pytestmark = pytest.mark.skipif(not supports_packing(torch.device("cpu"), torch.float32),
                                reason="torch built without oneDNN")


_randomise_bn = randomise_bn


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return _randomise_bn(MotionNet())


def _bev(b, h, w, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 5, h, w, 13, generator=g) < 0.08


@pytest.mark.parametrize("b, h, w", [(1, 64, 64), (2, 32, 48), (1, 16, 80)])
@pytest.mark.parametrize("phase_decoder", [True, False])
def test_fp32_matches_reference(net, b, h, w, phase_decoder):
    bev = _bev(b, h, w)
    with torch.inference_mode():
        inc, cls, st = net(bev)
        feats_ref = net.features(bev)
        plan = FrozenMotionNet(net, torch.float32, "cpu", phase_decoder=phase_decoder)
        feats, inc_f, cls_f, st_f = plan(bev)
    assert inc_f.shape == (b, 20, 2, h, w) and cls_f.shape == (b, 5, h, w) and st_f.shape == (b, 2, h, w)
    for got, ref in [(feats, feats_ref), (inc_f.reshape(-1, 2, h, w), inc), (cls_f, cls), (st_f, st)]:
        assert (got - ref).abs().max() <= 1e-4


@pytest.mark.parametrize("phase_decoder", [True, False])
def test_bf16_error_at_most_twice_the_reference_in_bf16(net, phase_decoder):
    bev = _bev(1, 64, 64, seed=3)
    with torch.inference_mode():
        ref64 = MotionNet().double().eval()
        ref64.load_state_dict(net.state_dict())
        truth = ref64(bev)
        ref16 = MotionNet().eval()
        ref16.load_state_dict(net.state_dict())
        ref16 = ref16.to(torch.bfloat16)
        base = ref16(bev)
        _, inc, cls, st = FrozenMotionNet(net, torch.bfloat16, "cpu", phase_decoder=phase_decoder)(bev)
    for got, b, t in [(inc.reshape(-1, 2, 64, 64), base[0], truth[0]), (cls, base[1], truth[1]),
                      (st, base[2], truth[2])]:
        err, err_ref = (got.double() - t).abs().max(), (b.double() - t).abs().max()
        assert err <= 2 * err_ref, (err, err_ref)


def test_fold_batchnorm_is_exact_in_float64():
    conv, bn = nn.Conv2d(3, 4, 3, padding=1), _randomise_bn(nn.Sequential(nn.BatchNorm2d(4)))[0]
    x = torch.randn(2, 3, 5, 5, dtype=torch.float64)
    w, b = fold_batchnorm(conv, bn)
    ref = bn.double()(conv.double()(x))
    assert torch.allclose(torch.nn.functional.conv2d(x, w, b, padding=1), ref, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("stride, padding, k", [(1, 1, 3), (2, 1, 3), (1, 0, 1), (1, (0, 0), (3, 1))])
def test_packed_conv_relu_and_add(dtype, stride, padding, k):
    if not supports_packing(torch.device("cpu"), dtype):
        pytest.skip(f"oneDNN lacks {dtype} here")
    kh, kw = (k, k) if isinstance(k, int) else k
    g = torch.Generator().manual_seed(0)
    w, bias = torch.randn(8, 6, kh, kw, generator=g) * 0.2, torch.randn(8, generator=g)
    x = torch.randn(2, 6, 9, 7, generator=g).to(dtype)
    conv = PackedConv(w, bias, stride, padding, dtype=dtype)
    ref = torch.nn.functional.conv2d(x.double(), w.double(), bias.double(), stride, padding)
    tol = 1e-4 if dtype == torch.float32 else 0.1
    y = conv(x, relu=False)
    assert y.dtype == dtype and y.is_contiguous(memory_format=torch.channels_last)
    assert (y.double() - ref).abs().max() <= tol
    assert (conv(x).double() - ref.relu()).abs().max() <= tol
    add = torch.randn(ref.shape, generator=g).to(dtype)
    assert (conv(x, add=add).double() - (ref + add.double()).relu()).abs().max() <= tol
    assert (conv(x[:1]).double() - ref[:1].relu()).abs().max() <= tol  # another shape: new pack
    assert len(conv._packs) == 2


def test_packed_conv_refuses_another_dtype():
    conv = PackedConv(torch.randn(4, 3, 3, 3), None, 1, 1, dtype=torch.float32)
    with pytest.raises(TypeError, match="input dtype torch.bfloat16"):
        conv(torch.randn(1, 3, 8, 8).bfloat16())


def test_plan_is_not_used_for_training_of_priormotion():
    from priormotion_rt.models.priormotion import build_priormotion
    model = build_priormotion(seed=0)
    model.stage1_plan = FrozenMotionNet(model.eval(), torch.float32, "cpu")
    bev = _bev(1, 64, 64)
    feats = model.train().stage1(bev)[0]  # grad mode: the reference path, differentiable
    assert feats.requires_grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_frozen_fsd_matches_the_reference_decoder(dtype):
    from priormotion_rt.frozen import FrozenFSD
    from priormotion_rt.models.dspg import FSD
    torch.manual_seed(0)
    fsd = FSD(hidden=16, feature_channels=32, channels=32).eval()
    with torch.no_grad():
        fsd.conv2.weight.normal_()  # undo the small-step init so errors are visible
    hs = torch.randn(2, 3, 16, 6, 5)
    feats = torch.randn(2, 32, 24, 20)
    with torch.inference_mode():
        truth = fsd.double()(hs.double(), feats.double())
        out = FrozenFSD(fsd, dtype, "cpu")(hs.to(dtype), feats.to(dtype))
        base = FSD(16, 32, 32).eval()
        base.load_state_dict(fsd.state_dict())
        base = base.to(dtype)(hs.to(dtype), feats.to(dtype))
    assert out.shape == truth.shape == (2, 3, 2, 24, 20) and out.dtype == dtype
    err = (out.double() - truth).abs().max()
    if dtype == torch.float32:
        assert err <= 1e-4
    else:
        assert err <= 2 * (base.double() - truth).abs().max()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_frozen_tsa_matches_the_reference_block(dtype):
    from priormotion_rt.frozen import FrozenTSA
    from priormotion_rt.models.attention import TemporalSelfAttentionBlock
    torch.manual_seed(0)
    blk = TemporalSelfAttentionBlock(32, 4, 64).eval()
    with torch.no_grad():
        blk.norm1.weight.uniform_(0.5, 1.5)
        blk.norm2.bias.uniform_(-0.2, 0.2)
    x = torch.randn(37, 20, 32)
    with torch.inference_mode():
        truth = TemporalSelfAttentionBlock(32, 4, 64).double().eval()
        truth.load_state_dict(blk.state_dict())
        truth = truth(x.double())
        out = FrozenTSA(blk, dtype, "cpu")(x.to(dtype))
        base = TemporalSelfAttentionBlock(32, 4, 64).eval()
        base.load_state_dict(blk.state_dict())
        base = base.to(dtype)(x.to(dtype))
    assert out.shape == (37, 20, 32) and out.dtype == dtype
    err = (out.double() - truth).abs().max()
    if dtype == torch.float32:
        assert err <= 1e-4
    else:
        assert err <= 2 * (base.double() - truth).abs().max()


def test_tsa_plan_is_skipped_with_grad():
    from priormotion_rt.frozen import FrozenTSA
    from priormotion_rt.models.attention import TemporalSelfAttentionBlock
    blk = TemporalSelfAttentionBlock(16, 2, 32).eval()
    blk.plan, blk.native = FrozenTSA(blk, torch.float32, "cpu"), True
    y = blk(torch.randn(3, 5, 16, requires_grad=True))
    assert y.requires_grad  # grad mode: the reference path


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_frozen_local_motion_matches_the_reference_encoder(dtype):
    from priormotion_rt.frozen import FrozenLocalMotion
    from priormotion_rt.models.rvpe import LocalMotionEncoder
    torch.manual_seed(0)
    enc = _randomise_bn(LocalMotionEncoder(20, (8, 16), 64))
    m0 = torch.randn(2, 20, 2, 32, 48)
    with torch.inference_mode():
        truth = LocalMotionEncoder(20, (8, 16), 64).double().eval()
        truth.load_state_dict(enc.state_dict())
        truth = truth(m0.double())
        out = FrozenLocalMotion(enc, dtype, "cpu")(m0.to(dtype))
        base = LocalMotionEncoder(20, (8, 16), 64).eval()
        base.load_state_dict(enc.state_dict())
        base = base.to(dtype)(m0.to(dtype))
    assert out.shape == truth.shape == (2, 64, 8, 12) and out.dtype == dtype
    err = (out.double() - truth).abs().max()
    if dtype == torch.float32:
        assert err <= 1e-4
    else:
        assert err <= 2 * (base.double() - truth).abs().max()


def test_packed_conv_3d():
    g = torch.Generator().manual_seed(0)
    w, b = torch.randn(4, 3, 3, 3, 3, generator=g), torch.randn(4, generator=g)
    x = torch.randn(1, 3, 6, 10, 8, generator=g)
    conv = PackedConv(w, b, 2, 1, dtype=torch.float32)
    ref = torch.nn.functional.conv3d(x.double(), w.double(), b.double(), 2, 1)
    assert (conv(x).double() - ref.relu()).abs().max() <= 1e-4
    with pytest.raises(ValueError, match="4-D or 5-D"):
        PackedConv(torch.zeros(3, 3), None, dtype=torch.float32)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("out_channels", [None, 24])
def test_frozen_pattern_branch_matches_the_reference(dtype, out_channels):
    from priormotion_rt.frozen import FrozenPatternBranch
    from priormotion_rt.models.dspg import PatternBranch
    torch.manual_seed(0)
    br = _randomise_bn(PatternBranch(16, 32, 2, out_channels))
    x = torch.randn(2, 16, 12, 10)
    with torch.inference_mode():
        truth = PatternBranch(16, 32, 2, out_channels).double().eval()
        truth.load_state_dict(br.state_dict())
        truth = truth(x.double())
        out = FrozenPatternBranch(br, dtype, "cpu")(x.to(dtype))
        base = PatternBranch(16, 32, 2, out_channels).eval()
        base.load_state_dict(br.state_dict())
        base = base.to(dtype)(x.to(dtype))
    assert out.shape == truth.shape and out.dtype == dtype
    err = (out.double() - truth).abs().max()
    if dtype == torch.float32:
        assert err <= 1e-4
    else:
        assert err <= 2 * (base.double() - truth).abs().max()
