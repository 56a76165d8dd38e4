# SPDX-License-Identifier: Apache-2.0
"""fsd_decode and the corner weights: the low-resolution FSD step equals the full-resolution one."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt.ops import fsd_corner_weight, fsd_decode, fsd_decode_reference

from conftest import DEVICES, ISA_CAPABILITIES, run_under_capability, step_maps

# Max abs error vs float64 allowed per dtype, relative to the output's scale (values are O(10)).
TOL = {torch.float32: 1e-5, torch.bfloat16: 2e-2, torch.float16: 3e-3}


def _case(b, c, cin, h, w, k, s, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    return r(b, cin, h, w), r(c, cin, 3, 3), r(b, c, h * s, w * s), r(k, c), r(k)


def _full_res(hid, w3, base, w2, b2, s):
    """What FSD computes: conv2(relu(conv3x3(up_s(h)) + base))."""
    up = F.interpolate(hid, scale_factor=s, mode="nearest")
    return F.conv2d(torch.relu(F.conv2d(up, w3, padding=1) + base), w2[:, :, None, None], b2)


@pytest.mark.parametrize("s", [2, 3, 4])
def test_corner_convolution_is_the_upsampled_convolution(s):
    hid, w3, base, w2, b2 = _case(2, 5, 3, 4, 6, 2, s)
    corners = F.conv2d(hid, fsd_corner_weight(w3, s), padding=1)
    up = F.interpolate(hid, scale_factor=s, mode="nearest")
    full = F.conv2d(up, w3, padding=1)
    blocks = corners.reshape(2, s, s, 5, 5, 7).permute(0, 3, 1, 2, 4, 5).reshape(2, 5 * s * s, 5, 7)
    assert torch.allclose(F.pixel_shuffle(blocks, s)[:, :, 1:4 * s + 1, 1:6 * s + 1], full, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("b, c, h, w, k, s", [(1, 32, 8, 8, 2, 4), (2, 20, 5, 7, 3, 4),
                                              (1, 17, 3, 4, 1, 2), (1, 40, 2, 3, 9, 3)])
def test_matches_float64(device, dtype, b, c, h, w, k, s):
    hid, w3, base, w2, b2 = _case(b, c, 6, h, w, k, s)
    corners = F.conv2d(hid, fsd_corner_weight(w3, s), padding=1)
    truth = _full_res(hid, w3, base, w2, b2, s)
    dev = lambda t: t.to(device, dtype).contiguous(memory_format=torch.channels_last)  # noqa: E731
    out = fsd_decode(dev(corners), dev(base), w2.float().to(device), b2.float().to(device), s,
                     backend="native")
    assert out.shape == (b, k, h * s, w * s) and out.dtype == dtype and out.is_contiguous()
    scale = truth.abs().max()
    err = (out.double().cpu() - truth).abs().max() / scale
    ref_err = (fsd_decode_reference(corners.to(dtype), base.to(dtype), w2.float(), b2.float(), s)
               .double() - truth).abs().max() / scale
    assert err <= max(TOL[dtype], 2 * ref_err), (err, ref_err)


def test_nchw_inputs_and_input_dtype_weights():
    hid, w3, base, w2, b2 = _case(1, 8, 4, 3, 3, 2, 4)
    corners = F.conv2d(hid, fsd_corner_weight(w3, 4), padding=1).float()
    a = fsd_decode(corners, base.float(), w2.float(), b2.float(), 4, backend="native")
    b = fsd_decode(corners.contiguous(memory_format=torch.channels_last),
                   base.float().contiguous(memory_format=torch.channels_last), w2.float(),
                   b2.float(), 4, backend="native")
    assert torch.equal(a, b)
    assert torch.allclose(a, fsd_decode_reference(corners, base.float(), w2.float(), b2.float(), 4),
                          atol=1e-5)


@pytest.mark.parametrize("w", [2, 20])  # rows of 4 and of 40 pixels
def test_nan_survives_relu(w):
    hid, w3, base, w2, b2 = _case(1, 4, 2, 2, w, 1, 2)
    corners = F.conv2d(hid, fsd_corner_weight(w3, 2), padding=1).float()
    base = base.float()
    base[0, 1, 2, 3] = float("nan")
    base[0, 2, 1, 2 * w - 1] = float("nan")  # the last pixel of a row
    out = fsd_decode(corners, base, w2.float(), b2.float(), 2, backend="native")
    assert out[0, 0, 2, 3].isnan() and out[0, 0, 1, 2 * w - 1].isnan() and out.isnan().sum() == 2
    ok = ~out.isnan()
    ref = fsd_decode_reference(corners, base, w2.float(), b2.float(), 2)
    assert torch.allclose(out[ok], ref[ok], atol=1e-5)


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_matches_float64(capability):
    """The portable rows, the AVX2 and the AVX-512 anchor rows (ATEN_CPU_CAPABILITY picks one; C
    = 17, 20, 40 leave tails of both widths): the float64 cases, NaN, and the stepped calls."""
    run_under_capability(capability, """
        import itertools, torch
        import test_fsd_decode as t
        for dtype in t.TOL:
            for case in [(1, 32, 8, 8, 2, 4), (2, 20, 5, 7, 3, 4), (1, 17, 3, 4, 1, 2),
                         (1, 40, 2, 3, 9, 3), (1, 7, 3, 3, 8, 2)]:
                t.test_matches_float64("cpu", dtype, *case)
            for layout, case in itertools.product(["bt", "nchw"], [(1, 5, 32, 2), (2, 3, 20, 3)]):
                t.test_steps_equal_one_step_calls("cpu", dtype, layout, *case)
        for w in (2, 20):
            t.test_nan_survives_relu(w)
        print("ok")
    """)


def test_empty_and_opcheck():
    out = fsd_decode(torch.zeros(0, 8, 3, 3), torch.zeros(0, 2, 4, 4), torch.zeros(1, 2),
                     torch.zeros(1), 2, backend="native")
    assert out.shape == (0, 1, 4, 4)
    hid, w3, base, w2, b2 = _case(1, 4, 2, 2, 3, 2, 2)
    corners = F.conv2d(hid, fsd_corner_weight(w3, 2), padding=1).float()
    torch.library.opcheck(torch.ops.priormotion.fsd_decode.default,
                          (corners, base.float(), w2.float(), b2.float(), 2))


def _step_corners(b, t, c, h, w, s, layout, dtype, device, seed=1):
    """Corners of t steps as (B, T, s*s*C, h+1, w+1) in one of the layouts the op reads
    (conftest.step_maps)."""
    return step_maps(b, t, (s * s * c, h + 1, w + 1), layout, dtype, device, seed)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("layout", ["bt", "tb", "nchw"])
@pytest.mark.parametrize("b, t, c, k", [(1, 5, 32, 2), (2, 3, 20, 3), (3, 1, 16, 1)])
def test_steps_equal_one_step_calls(device, dtype, layout, b, t, c, k):
    """(B, T, ...) corners: step t has the bits of the one-step op on corners[:, t], whatever the
    order of the maps in memory, and the reference's value within the table."""
    h, w, s = 3, 5, 4
    corners = _step_corners(b, t, c, h, w, s, layout, dtype, device)
    g = torch.Generator().manual_seed(2)
    base = torch.randn(b, c, h * s, w * s, generator=g).to(device, dtype).contiguous(
        memory_format=torch.channels_last)
    w2, b2 = torch.randn(k, c, generator=g).to(device), torch.randn(k, generator=g).to(device)
    out = fsd_decode(corners, base, w2, b2, s, backend="native")
    assert out.shape == (b, t, k, h * s, w * s) and out.dtype == dtype and out.is_contiguous()
    for i in range(t):
        one = fsd_decode(corners[:, i].contiguous(memory_format=torch.channels_last), base, w2, b2,
                         s, backend="native")
        assert torch.equal(out[:, i], one), i
    ref = fsd_decode_reference(corners.double().cpu(), base.double().cpu(), w2.double().cpu(),
                               b2.double().cpu(), s)
    err = (out.double().cpu() - ref).abs().max() / ref.abs().max()
    assert err <= TOL[dtype], err


def test_steps_nan_stays_in_its_step_and_zero_steps():
    corners = _step_corners(1, 3, 4, 2, 3, 2, "tb", torch.float32, "cpu")
    base = torch.randn(1, 4, 4, 6)
    w2, b2 = torch.randn(2, 4), torch.randn(2)
    # the (T, B)-transposed maps through the dispatcher's checks (NaN-free: opcheck compares values)
    torch.library.opcheck(torch.ops.priormotion.fsd_decode.default, (corners, base, w2, b2, 2))
    corners[0, 1, 5, 1, 1] = float("nan")  # phase (0, 1), channel 1 of anchor (1, 1): one pixel
    out = fsd_decode(corners, base, w2, b2, 2, backend="native")
    assert out[0, 1].isnan().any() and not out[0, 0].isnan().any() and not out[0, 2].isnan().any()
    assert out[0, 1].isnan().sum() == 2  # the pixel's two outputs
    ok = ~out.isnan()
    assert torch.allclose(out[ok], fsd_decode_reference(corners, base, w2, b2, 2)[ok], atol=1e-5)
    empty = fsd_decode(corners[:, :0], base, w2, b2, 2, backend="native")
    assert empty.shape == (1, 0, 2, 4, 6)
    assert fsd_decode_reference(corners[:, :0], base, w2, b2, 2).shape == (1, 0, 2, 4, 6)


@pytest.mark.parametrize("call, match", [
    (lambda: fsd_decode(torch.zeros(1, 2, 31, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(1), 2), r"or \(B, T, 8, 3, 3\) for T steps"),
    (lambda: fsd_decode(torch.zeros(2, 2, 8, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(1), 2), "corners must be"),
    (lambda: fsd_decode(torch.zeros(1, 2, 2, 8, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(1), 2), "corners must be"),
    (lambda: fsd_decode(torch.zeros(1, 32, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(1), 1), "scale must be >= 2"),
    (lambda: fsd_decode(torch.zeros(1, 31, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(1), 2), "corners must be"),
    (lambda: fsd_decode(torch.zeros(1, 8, 3, 3), torch.zeros(1, 2, 5, 4), torch.zeros(1, 2),
                        torch.zeros(1), 2), "base must be"),
    (lambda: fsd_decode(torch.zeros(1, 8, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 3),
                        torch.zeros(1), 2), "weight must be"),
    (lambda: fsd_decode(torch.zeros(1, 8, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                        torch.zeros(2), 2), "bias must be"),
    (lambda: fsd_decode(torch.zeros(1, 8, 3, 3).bfloat16(), torch.zeros(1, 2, 4, 4),
                        torch.zeros(1, 2), torch.zeros(1), 2), "corners must have base's dtype"),
    (lambda: fsd_decode(torch.zeros(1, 8, 3, 3, dtype=torch.int32),
                        torch.zeros(1, 2, 4, 4, dtype=torch.int32), torch.zeros(1, 2), torch.zeros(1),
                        2), "base must be float32"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


def test_corner_weight_rejects_scale_1():
    with pytest.raises(ValueError, match="scale must be >= 2"):
        fsd_corner_weight(torch.zeros(2, 2, 3, 3), 1)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("c, k", [(32, 2), (16, 1), (24, 3), (32, 4), (20, 2), (32, 5)])
def test_cuda_vector_path_equals_the_scalar_path(monkeypatch, dtype, c, k):
    """The 16-byte-vector kernel (C a multiple of the vector, K <= 4) gives the scalar kernel's
    bits; other shapes run the scalar kernel (PRIORMOTION_FSD_DECODE_SCALAR forces it)."""
    hid, w3, base, w2, b2 = _case(2, c, 6, 9, 7, k, 4, seed=5)
    corners = F.conv2d(hid, fsd_corner_weight(w3, 4), padding=1)
    cl = lambda t: t.to("cuda", dtype).contiguous(memory_format=torch.channels_last)  # noqa: E731
    args = (cl(corners), cl(base), w2.float().cuda(), b2.float().cuda(), 4)
    fast = fsd_decode(*args, backend="native")
    monkeypatch.setenv("PRIORMOTION_FSD_DECODE_SCALAR", "1")
    slow = fsd_decode(*args, backend="native")
    assert torch.equal(fast, slow)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("layout", ["bt", "tb"])
@pytest.mark.parametrize("b, t, c, h, w, k", [(1, 20, 32, 16, 16, 2), (2, 7, 32, 3, 5, 2),
                                              (1, 20, 32, 64, 64, 2), (2, 3, 24, 3, 5, 3)])
def test_cuda_steps_vector_path_equals_the_scalar_path(monkeypatch, dtype, layout, b, t, c, h, w, k):
    """Several steps per thread (the base run kept in registers for C = 32) and one step per
    thread (small maps: many thread groups) give the scalar kernel's bits, step by step."""
    s = 4
    corners = _step_corners(b, t, c, h, w, s, layout, dtype, "cuda", seed=7)
    g = torch.Generator().manual_seed(8)
    base = torch.randn(b, c, h * s, w * s, generator=g).to("cuda", dtype).contiguous(
        memory_format=torch.channels_last)
    w2, b2 = torch.randn(k, c, generator=g).cuda(), torch.randn(k, generator=g).cuda()
    fast = fsd_decode(corners, base, w2, b2, s, backend="native")
    monkeypatch.setenv("PRIORMOTION_FSD_DECODE_SCALAR", "1")
    slow = fsd_decode(corners, base, w2, b2, s, backend="native")
    assert torch.equal(fast, slow)
    one = fsd_decode(corners[:, t - 1].contiguous(memory_format=torch.channels_last), base, w2, b2,
                     s, backend="native")
    assert torch.equal(fast[:, t - 1], one)
