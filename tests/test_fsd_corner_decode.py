# SPDX-License-Identifier: Apache-2.0
"""fsd_corner_decode: FSD's step from the hidden map equals the full-resolution FSD, within the
tolerance table, on the tensor-core path (CUDA fp16/bf16 at PriorMotion's shapes) and the composite."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt.ops import (fsd_corner_decode, fsd_corner_decode_reference, fsd_corner_weight,
                                fsd_decode_reference)

from conftest import DEVICES

# Max abs error vs float64 relative to the output's scale, per dtype (or twice the unfused path's
# error in the same dtype, whichever is larger).
TOL = {torch.float32: 1e-5, torch.bfloat16: 2e-2, torch.float16: 3e-3}
CL = torch.channels_last
# (B, T, Cin, C, h, w, K, s): PriorMotion's FSD (the CUDA tensor-core path) at two map sizes with
# anchors not a multiple of a block's 256 rows, and shapes only the composite takes.
SHAPES = [(1, 20, 64, 32, 16, 16, 2, 4), (2, 3, 64, 32, 5, 7, 2, 4), (1, 2, 64, 32, 1, 1, 2, 4),
          (2, 3, 8, 20, 3, 5, 3, 4), (1, 2, 6, 17, 3, 4, 1, 2)]


def _case(b, t, cin, c, h, w, k, s, seed=0):
    """float64 inputs at realistic scales: unit-variance maps, fan-in-scaled weights."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    hid, w3 = r(b, t, cin, h, w), r(c, cin, 3, 3) / (3 * cin ** 0.5)
    return hid, w3, r(b, c, h * s, w * s), r(k, c) / c ** 0.5, r(k)


def _full_res(hid, w3, base, w2, b2, s):
    """What FSD computes per step: conv2(relu(conv3x3(up_s(h_t)) + base))."""
    b, t = hid.shape[:2]
    up = F.interpolate(hid.reshape(b * t, *hid.shape[2:]), scale_factor=s, mode="nearest")
    x = F.conv2d(up, w3, padding=1).reshape(b, t, -1, *up.shape[2:]) + base[:, None]
    return torch.einsum("kc,btcyx->btkyx", w2, torch.relu(x)) + b2[None, None, :, None, None]


def _hidden(hid, layout, dtype, device):
    """(B, T, Cin, h, w) in a layout the op reads: "tb" = the rollout's (T, B, h, w, Cin) buffer
    viewed (B, T, ...) (the engine's), "bt" = channels-last maps in (b, t) order, "nchw" = plain
    contiguous (copied once by the CUDA path)."""
    b, t = hid.shape[:2]
    x = hid.to(device, dtype)
    if layout == "tb":
        return x.transpose(0, 1).contiguous().reshape(t * b, *x.shape[2:]).contiguous(
            memory_format=CL).view(t, b, *x.shape[2:]).transpose(0, 1)
    if layout == "bt":
        return x.reshape(b * t, *x.shape[2:]).contiguous(memory_format=CL).view(b, t, *x.shape[2:])
    return x.contiguous()


def _unfused(hid, cw, base, w2, b2, s, dtype):
    """The engine's path before this op: the corner conv (float32 accumulation) stored in `dtype`,
    then fsd_decode's reference."""
    b, t = hid.shape[:2]
    corners = F.conv2d(hid.reshape(b * t, *hid.shape[2:]).to(dtype).float(), cw.to(dtype).float(),
                       padding=1).to(dtype)
    return fsd_decode_reference(corners.view(b, t, *corners.shape[1:]), base.to(dtype),
                                w2.float(), b2.float(), s)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("layout", ["tb", "bt", "nchw"])
@pytest.mark.parametrize("b, t, cin, c, h, w, k, s", SHAPES)
def test_matches_float64(device, dtype, layout, b, t, cin, c, h, w, k, s):
    if device == "cpu" and (h, w) == (16, 16) and layout != "tb":
        pytest.skip("the CPU composite at this size is covered by the tb layout")
    hid, w3, base, w2, b2 = _case(b, t, cin, c, h, w, k, s)
    cw = fsd_corner_weight(w3, s)
    truth = _full_res(hid, w3, base, w2, b2, s)
    out = fsd_corner_decode(_hidden(hid, layout, dtype, device), cw.to(device, dtype).contiguous(memory_format=CL),
                            base.to(device, dtype).contiguous(memory_format=CL), w2.float().to(device),
                            b2.float().to(device), s, backend="native")
    assert out.shape == (b, t, k, h * s, w * s) and out.dtype == dtype and out.is_contiguous()
    scale = truth.abs().max()
    err = (out.double().cpu() - truth).abs().max() / scale
    ref_err = (_unfused(hid, cw, base, w2, b2, s, dtype).double() - truth).abs().max() / scale
    assert err <= max(TOL[dtype], 2 * ref_err), (err, ref_err)


@pytest.mark.parametrize("device", DEVICES)
def test_one_step_maps_and_input_dtype_weights(device):
    """A 4-D hidden map is one step ((B, K, H, W) out, equal to the 5-D call's step), and weight/bias
    in the input dtype are accepted."""
    dtype = torch.float16 if device == "cuda" else torch.float32
    hid, w3, base, w2, b2 = _case(2, 2, 64, 32, 4, 6, 2, 4, seed=3)
    cw = fsd_corner_weight(w3, 4).to(device, dtype)
    hd, bd = hid.to(device, dtype), base.to(device, dtype)
    both = fsd_corner_decode(hd, cw, bd, w2.to(device, dtype), b2.to(device, dtype), 4, backend="native")
    one = fsd_corner_decode(hd[:, 1], cw, bd, w2.to(device, dtype), b2.to(device, dtype), 4,
                            backend="native")
    assert one.shape == (2, 2, 16, 24) and torch.equal(one, both[:, 1])


@pytest.mark.parametrize("device", DEVICES)
def test_nan_in_base_stays_in_its_pixel(device):
    """ReLU keeps NaN (torch.relu): a NaN base pixel makes that pixel's outputs NaN in every step,
    nothing else; the rest matches the reference."""
    dtype = torch.float16 if device == "cuda" else torch.float32
    hid, w3, base, w2, b2 = _case(1, 3, 64, 32, 4, 5, 2, 4, seed=4)
    base[0, 7, 5, 9] = float("nan")
    base[0, 0, 15, 19] = float("nan")  # the last pixel
    args = (hid.to(device, dtype), fsd_corner_weight(w3, 4).to(device, dtype), base.to(device, dtype),
            w2.float().to(device), b2.float().to(device), 4)
    out = fsd_corner_decode(*args, backend="native").cpu()
    nan = out.isnan()
    assert nan[0, :, :, 5, 9].all() and nan[0, :, :, 15, 19].all() and nan.sum() == 3 * 2 * 2
    ref = fsd_corner_decode_reference(*(a.cpu().double() if torch.is_tensor(a) else a for a in args),
                                      compute_dtype=torch.float64)
    err = (out.double() - ref)[~nan].abs().max() / ref[~nan].abs().max()
    assert err <= TOL[dtype], err


def test_empty_and_opcheck():
    hid, w3, base, w2, b2 = _case(1, 2, 4, 3, 2, 3, 2, 2)
    cw = fsd_corner_weight(w3, 2).float()
    args = (hid.float(), cw, base.float(), w2.float(), b2.float(), 2)
    torch.library.opcheck(torch.ops.priormotion.fsd_corner_decode.default, args)
    torch.library.opcheck(torch.ops.priormotion.fsd_corner_decode.default, (hid[:, 0].float(), *args[1:]))
    assert fsd_corner_decode(hid[:, :0].float(), *args[1:], backend="native").shape == (1, 0, 2, 4, 6)
    assert fsd_corner_decode(hid[:0].float(), cw, base[:0].float(), *args[3:],
                             backend="native").shape == (0, 2, 2, 4, 6)


_Z = torch.zeros


@pytest.mark.parametrize("call, match", [
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(32, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 1),
     "scale must be >= 2"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(32, 4, 2, 2), _Z(1, 2, 4, 5), _Z(1, 2), _Z(1), 2),
     "base must be"),
    (lambda: fsd_corner_decode(_Z(2, 2, 4, 2, 2), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 2),
     "hidden must be"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 3, 2), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 2),
     "hidden must be"),
    (lambda: fsd_corner_decode(_Z(1, 4, 2, 2, 1, 1), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 2),
     "hidden must be"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 5, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 2),
     r"corner_weight must be \(scale\*scale\*C, Cin, 2, 2\) = \(8, 4, 2, 2\)"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 4, 3, 3), _Z(1, 2, 4, 4), _Z(1, 2), _Z(1), 2),
     "corner_weight must be"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2).bfloat16(), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2),
                               _Z(1), 2), "hidden must have base's dtype"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 4, 2, 2).half(), _Z(1, 2, 4, 4), _Z(1, 2),
                               _Z(1), 2), "corner_weight must have base's dtype"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 3), _Z(1), 2),
     "weight must be"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4), _Z(1, 2), _Z(2), 2),
     "bias must be"),
    (lambda: fsd_corner_decode(_Z(1, 2, 4, 2, 2), _Z(8, 4, 2, 2), _Z(1, 2, 4, 4).int(), _Z(1, 2),
                               _Z(1), 2), "base must be float32"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("b, t, h, w", [(1, 20, 64, 64), (2, 3, 5, 7)])
def test_cuda_tensor_core_path(monkeypatch, dtype, b, t, h, w):
    """The tensor-core kernel at PriorMotion's shapes (20 steps of 64 x 64 at batch 1, from the
    rollout's (T, B) buffer): one or two anchor tiles a warp give the same bits (each anchor's sums
    are the same instructions either way); against the composite (float32 conv) within the table."""
    hid, w3, base, w2, b2 = _case(b, t, 64, 32, h, w, 2, 4, seed=6)
    args = (_hidden(hid, "tb", dtype, "cuda"), fsd_corner_weight(w3, 4).to("cuda", dtype),
            base.to("cuda", dtype).contiguous(memory_format=CL), w2.float().cuda(), b2.float().cuda(), 4)
    two = fsd_corner_decode(*args, backend="native")
    monkeypatch.setenv("PRIORMOTION_FSD_FUSED_TILES", "1")
    one = fsd_corner_decode(*args, backend="native")
    assert torch.equal(one, two)
    monkeypatch.setenv("PRIORMOTION_FSD_CORNER_DECODE_COMPOSITE", "1")
    comp = fsd_corner_decode(*args, backend="native")
    scale = comp.float().abs().max()
    assert (two.float() - comp.float()).abs().max() / scale <= TOL[dtype]
    torch.cuda.synchronize()
