# SPDX-License-Identifier: Apache-2.0
"""motion_heads: MotionNet's heads + post-processing (fused on CUDA) against the float64 reference,
and its post-processing against motion_postprocess's definition bit for bit."""
import pytest
import torch

from priormotion_rt.ops import motion_heads, motion_heads_reference, motion_postprocess_reference
from priormotion_rt.ops.motion_heads import motion_heads_unfused

from conftest import DEVICES

# Raw outputs: max |out - reference| relative to max |reference| (the reference rounds the 3x3
# output and the logits to the dtype as the op does; the sum order differs).
TOL = {torch.float32: 1e-5, torch.bfloat16: 2e-2, torch.float16: 2e-3}


def _case(b, h, w, f=32, m=96, classes=5, steps=20, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    cout = classes + 2 * steps + 2
    feats = torch.relu(torch.randn(b, f, h, w, generator=g)).to(dtype)
    feats = feats.contiguous(memory_format=torch.channels_last)
    w1, b1 = torch.randn(m, f, 3, 3, generator=g) / 12, torch.randn(m, generator=g) / 4
    w2, b2 = torch.randn(cout, m, 1, 1, generator=g) / 8, torch.randn(cout, generator=g) / 4
    return feats, w1, b1, w2, b2


def _rel(out, ref):
    """Relative max error over the finite entries; NaN/Inf must sit where the reference has them."""
    out, ref = out.cpu().double(), ref.double()
    assert torch.equal(out.isnan(), ref.isnan()) and torch.equal(out.isinf(), ref.isinf())
    ok = torch.isfinite(ref)
    return ((out[ok] - ref[ok]).abs().max() / ref[ok].abs().max()).item()


def _check(out, ref, dtype, threshold=0.2):
    inc, cls, st, disp, keep = out
    for o, r in zip((inc, cls, st), ref[:3]):
        assert o.shape == r.shape and o.dtype == torch.float32 and o.is_contiguous()
        assert _rel(o, r) <= TOL[dtype]
    # The post-processing is motion_postprocess's, exactly, on the op's own logits.
    d, k = motion_postprocess_reference(inc.cpu(), cls.cpu(), st.cpu(), threshold)
    assert torch.equal(keep.cpu(), k) and torch.equal(disp.cpu(), d)
    assert disp.shape == ref[3].shape and keep.dtype == torch.bool and keep.shape == ref[4].shape


def _dtypes(device):
    return [torch.float32, torch.bfloat16] + ([torch.float16] if device == "cuda" else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("b, h, w, f, m, classes, steps", [
    (1, 32, 48, 32, 96, 5, 20),   # MotionNet's heads (CUDA fp16/bf16: the fused kernel)
    (2, 21, 35, 32, 96, 3, 4),    # partial 8 x 16 tiles, fewer outputs, a batch
    (1, 9, 17, 16, 64, 5, 2),     # other widths: the composite
])
def test_matches_the_reference(device, b, h, w, f, m, classes, steps):
    for dtype in _dtypes(device):
        feats, w1, b1, w2, b2 = _case(b, h, w, f, m, classes, steps, dtype=dtype)
        out = motion_heads(*(x.to(device) for x in (feats, w1, b1, w2, b2)), classes, 0.2,
                           backend="native")
        assert out[0].device.type == device
        _check(out, motion_heads_reference(feats, w1, b1, w2, b2, classes, 0.2), dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_fused_equals_the_unfused_layers(dtype):
    feats, w1, b1, w2, b2 = (x.cuda() for x in _case(1, 64, 64, seed=1, dtype=dtype))
    fused = motion_heads(feats, w1, b1, w2, b2, 5, 0.2, backend="native")
    two = motion_heads_unfused(feats, w1, b1, w2, b2, 5, 0.2)
    for a, r in zip(fused[:3], two[:3]):
        assert _rel(a, r.cpu()) <= TOL[dtype]
    assert fused[4].any() and not fused[4].all()  # a case where the mask matters both ways


@pytest.mark.cuda
def test_fused_nan_no_bias_and_strided_features():
    """NaN features give NaN logits and motion_postprocess's NaN rules; no biases; features not
    channels-last are taken as well."""
    feats, w1, _, w2, _ = _case(1, 16, 32, seed=2, dtype=torch.float16)
    feats[0, 3, 5, 7] = float("nan")
    out = motion_heads(feats.cuda(), w1.cuda(), None, w2.cuda(), None, 5, 0.2, backend="native")
    ref = motion_heads_reference(feats, w1, None, w2, None, 5, 0.2)
    assert torch.equal(out[1].isnan().cpu(), ref[1].isnan()) and out[1].isnan().any()
    _check(tuple(o for o in out), ref, torch.float16)
    plain = motion_heads(feats.contiguous().cuda(), w1.cuda(), None, w2.cuda(), None, 5, 0.2,
                         backend="native")
    for a, p in zip(out, plain):  # the same kernel on the same values: the same bits, NaN included
        bits = torch.int32 if a.is_floating_point() else torch.uint8
        assert torch.equal(a.cpu().view(bits), p.cpu().view(bits))


@pytest.mark.cuda
def test_fused_in_a_cuda_graph():
    feats, w1, b1, w2, b2 = (x.cuda() for x in _case(1, 32, 32, seed=3, dtype=torch.float16))
    eager = motion_heads(feats, w1, b1, w2, b2, 5, 0.2, backend="native")
    g, s = torch.cuda.CUDAGraph(), torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        motion_heads(feats, w1, b1, w2, b2, 5, 0.2, backend="native")
        with torch.cuda.graph(g, stream=s):
            out = motion_heads(feats, w1, b1, w2, b2, 5, 0.2, backend="native")
    torch.cuda.current_stream().wait_stream(s)
    g.replay()
    torch.cuda.synchronize()
    for a, e in zip(out, eager):
        assert torch.equal(a, e)


@pytest.mark.parametrize("device", DEVICES)
def test_weights_in_the_dtype_equal_float32_weights(device):
    """The engine hands w1 (channels-last) and w2 over already in its dtype: the same bits as
    float32 weights, which the op rounds to the dtype itself."""
    dtype = torch.float16 if device == "cuda" else torch.bfloat16
    feats, w1, b1, w2, b2 = (x.to(device) for x in _case(1, 16, 32, seed=7, dtype=dtype))
    a = motion_heads(feats, w1, b1, w2, b2, 5, 0.2, backend="native")
    b = motion_heads(feats, w1.to(dtype).contiguous(memory_format=torch.channels_last), b1,
                     w2.to(dtype), b2, 5, 0.2, backend="native")
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_empty_and_opcheck():
    feats, w1, b1, w2, b2 = _case(1, 4, 6, classes=3, steps=2)
    assert motion_heads(feats[:0], w1, b1, w2, b2, 3, backend="native")[0].shape == (0, 2, 2, 4, 6)
    torch.library.opcheck(torch.ops.priormotion.motion_heads.default,
                          (feats, w1, b1, w2, b2, 3, 0.2))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("make, match", [
    (lambda a: (a[0][0], *a[1:], 5, 0.2), "features must be"),
    (lambda a: (a[0].int(), *a[1:], 5, 0.2), "features must be"),
    (lambda a: (a[0], a[1][:, :16], *a[2:], 5, 0.2), "w1 must be"),
    (lambda a: (*a[:3], a[3][:46], a[4], 5, 0.2), "w2 must be"),  # 5 + 2T + 2 cannot be 46
    (lambda a: (*a[:3], a[3].double(), a[4], 5, 0.2), "w2 must be"),
    (lambda a: (a[0], a[1], a[2][:3], *a[3:], 5, 0.2), "b1 must be"),
    (lambda a: (*a[:4], a[4][:3], 5, 0.2), "b2 must be"),
    (lambda a: (*a, 1, 0.2), "num_classes must be"),
    (lambda a: (*a, 5, float("nan")), "threshold must be"),
])
def test_bad_inputs_name_the_argument(device, make, match):
    args = [x.to(device) for x in _case(1, 8, 8)]
    with pytest.raises(RuntimeError, match=match):
        motion_heads(*make(args), backend="native")


@pytest.mark.cuda
def test_weights_on_another_device_are_refused():
    feats, w1, b1, w2, b2 = _case(1, 8, 8, dtype=torch.float16)
    with pytest.raises(RuntimeError, match="w1 must be .* on the features' device"):
        motion_heads(feats.cuda(), w1, b1.cuda(), w2.cuda(), b2.cuda(), 5, 0.2, backend="native")
    with pytest.raises(RuntimeError, match="b2 must be .* on the features' device"):
        motion_heads(feats.cuda(), w1.cuda(), b1.cuda(), w2.cuda(), b2, 5, 0.2, backend="native")
