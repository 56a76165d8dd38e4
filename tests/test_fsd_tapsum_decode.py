# SPDX-License-Identifier: Apache-2.0
"""fsd_tapsum_decode and the tap-sum weights: 9 maps of a 1x1 convolution give the full-resolution
FSD step."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt.ops import fsd_tapsum_decode, fsd_tapsum_decode_reference, fsd_tapsum_weight

from conftest import DEVICES, ISA_CAPABILITIES, run_under_capability, step_maps

# Max abs error vs float64 allowed per dtype, relative to the output's scale (values are O(10));
# the sums' rounding counts up to 9 times (the module doc), hence wider than fsd_decode's table.
TOL = {torch.float32: 1e-5, torch.bfloat16: 4e-2, torch.float16: 6e-3}


def _case(b, c, cin, h, w, k, s, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    return r(b, cin, h, w), r(c, cin, 3, 3), r(b, c, h * s, w * s), r(k, c), r(k)


def _full_res(hid, w3, base, w2, b2, s):
    """What FSD computes: conv2(relu(conv3x3(up_s(h)) + base))."""
    up = F.interpolate(hid, scale_factor=s, mode="nearest")
    return F.conv2d(torch.relu(F.conv2d(up, w3, padding=1) + base), w2[:, :, None, None], b2)


def _sums(hid, w3):
    return F.conv2d(hid, fsd_tapsum_weight(w3))


@pytest.mark.parametrize("s", [2, 3, 4, 5])
@pytest.mark.parametrize("h, w", [(1, 1), (1, 3), (4, 6), (5, 2)])
def test_tap_sums_are_the_upsampled_convolution(s, h, w):
    """The identity the op rests on, in float64: every phase of every cell, the borders included."""
    hid, w3, base, w2, b2 = _case(2, 5, 3, h, w, 2, s)
    out = fsd_tapsum_decode_reference(_sums(hid, w3), base, w2, b2, s)
    assert torch.allclose(out, _full_res(hid, w3, base, w2, b2, s), atol=1e-11)


def test_tapsum_weight_blocks():
    """Block (ty, tx) sums the taps of its types: all = the 3 taps, before = tap 0, after = tap 2."""
    w3 = torch.arange(2 * 1 * 9, dtype=torch.float64).reshape(2, 1, 3, 3)
    tw = fsd_tapsum_weight(w3)
    assert tw.shape == (18, 1, 1, 1)
    blocks = tw.reshape(3, 3, 2)
    assert torch.equal(blocks[0, 0], w3.sum((1, 2, 3)))
    assert torch.equal(blocks[1, 2], w3[:, 0, 0, 2])
    assert torch.equal(blocks[2, 0], w3[:, 0, 2, :].sum(-1))
    assert torch.equal(blocks[0, 1], w3[:, 0, :, 0].sum(1))
    with pytest.raises(ValueError, match="weight must be"):
        fsd_tapsum_weight(torch.zeros(2, 2, 2, 2))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("b, c, h, w, k, s", [(1, 32, 8, 8, 2, 4), (2, 20, 5, 7, 3, 4),
                                              (1, 17, 3, 4, 1, 2), (1, 40, 2, 3, 9, 3),
                                              (1, 7, 1, 1, 2, 4)])
def test_matches_float64(device, dtype, b, c, h, w, k, s):
    hid, w3, base, w2, b2 = _case(b, c, 6, h, w, k, s)
    sums = _sums(hid, w3)
    truth = _full_res(hid, w3, base, w2, b2, s)
    dev = lambda t: t.to(device, dtype).contiguous(memory_format=torch.channels_last)  # noqa: E731
    out = fsd_tapsum_decode(dev(sums), dev(base), w2.float().to(device), b2.float().to(device), s,
                            backend="native")
    assert out.shape == (b, k, h * s, w * s) and out.dtype == dtype and out.is_contiguous()
    scale = truth.abs().max()
    err = (out.double().cpu() - truth).abs().max() / scale
    ref_err = (fsd_tapsum_decode_reference(sums.to(dtype), base.to(dtype), w2.float(), b2.float(), s)
               .double() - truth).abs().max() / scale
    assert err <= max(TOL[dtype], 2 * ref_err), (err, ref_err)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_sums_within_twice_plain_pytorch(device, dtype):
    """The precision contract at FSD's shapes on a state like the rollout's (tanh-valued, smooth):
    with the sums rounded to the dtype (the engines' 1x1 convolution output), the op's error
    against float64 is at most twice that of plain PyTorch's FSD step in the dtype (its inputs and
    each convolution's output rounded once: the best that dtype's eager conv can do)."""
    g = torch.Generator().manual_seed(3)
    hid = torch.tanh(1.5 * F.avg_pool2d(torch.randn(1, 64, 18, 18, generator=g, dtype=torch.float64),
                                        3, 1))
    w3 = torch.randn(32, 64, 3, 3, generator=g, dtype=torch.float64) / 24
    base = torch.randn(1, 32, 64, 64, generator=g, dtype=torch.float64) * 0.3
    w2, b2 = torch.randn(2, 32, generator=g, dtype=torch.float64) * 0.1, torch.zeros(2, dtype=torch.float64)
    truth = _full_res(hid, w3, base, w2, b2, 4)
    r = lambda t: t.to(dtype).double()  # noqa: E731
    up = F.interpolate(r(hid), scale_factor=4, mode="nearest")
    pre = r(r(F.conv2d(up, r(w3), padding=1)) + r(base))
    plain = r(F.conv2d(r(torch.relu(pre)), r(w2)[:, :, None, None], r(b2)))
    sums = r(F.conv2d(r(hid), r(fsd_tapsum_weight(w3))))  # weights rounded once from float64 sums
    cl = lambda t: t.to(device, dtype).contiguous(memory_format=torch.channels_last)  # noqa: E731
    out = fsd_tapsum_decode(cl(sums), cl(base), w2.float().to(device), b2.float().to(device), 4,
                            backend="native").double().cpu()
    err, plain_err = (out - truth).abs(), (plain - truth).abs()
    assert err.max() <= 2 * plain_err.max(), (err.max(), plain_err.max())
    assert err.pow(2).mean().sqrt() <= 2 * plain_err.pow(2).mean().sqrt()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_float32_sums_with_a_half_base(device, dtype):
    hid, w3, base, w2, b2 = _case(1, 16, 4, 3, 5, 2, 4, seed=4)
    sums = _sums(hid, w3).float().to(device).contiguous(memory_format=torch.channels_last)
    base_d = base.to(device, dtype)
    out = fsd_tapsum_decode(sums, base_d, w2.float().to(device), b2.float().to(device), 4,
                            backend="native")
    assert out.dtype == dtype
    ref = fsd_tapsum_decode_reference(sums.cpu(), base_d.cpu(), w2.float(), b2.float(), 4)
    assert torch.allclose(out.cpu().float(), ref.float(), rtol=1e-2, atol=1e-2 * ref.abs().max().item())


def test_nchw_inputs_and_input_dtype_weights():
    hid, w3, base, w2, b2 = _case(1, 8, 4, 3, 3, 2, 4)
    sums = _sums(hid, w3).float()
    a = fsd_tapsum_decode(sums, base.float(), w2.float(), b2.float(), 4, backend="native")
    b = fsd_tapsum_decode(sums.contiguous(memory_format=torch.channels_last),
                          base.float().contiguous(memory_format=torch.channels_last), w2.float(),
                          b2.float(), 4, backend="native")
    assert torch.equal(a, b)
    assert torch.allclose(a, fsd_tapsum_decode_reference(sums, base.float(), w2.float(), b2.float(), 4),
                          atol=1e-5)
    half = fsd_tapsum_decode(sums.bfloat16(), base.bfloat16(), w2.bfloat16(), b2.bfloat16(), 4,
                             backend="native")
    assert half.dtype == torch.bfloat16


@pytest.mark.parametrize("w", [2, 20])
def test_nan_stays_in_its_pixels(w):
    """NaN in base: that pixel only. NaN in a sums value: exactly the pixels whose rule reads it,
    (all, all) at a cell is read by that cell's s*s pixels alone."""
    hid, w3, base, w2, b2 = _case(1, 4, 2, 3, w, 1, 2)
    sums, base = _sums(hid, w3).float(), base.float()
    base[0, 1, 2, 3] = float("nan")
    out = fsd_tapsum_decode(sums, base, w2.float(), b2.float(), 2, backend="native")
    assert out[0, 0, 2, 3].isnan() and out.isnan().sum() == 1
    base[0, 1, 2, 3] = 0.0
    sums[0, 2, 1, w - 1] = float("nan")  # block (all, all), channel 2, cell (1, w-1)
    out = fsd_tapsum_decode(sums, base, w2.float(), b2.float(), 2, backend="native")
    nan = out[0, 0].isnan()
    assert nan[2:4, 2 * w - 2:].all() and nan.sum() == 4
    ref = fsd_tapsum_decode_reference(sums, base, w2.float(), b2.float(), 2)
    assert torch.equal(ref[0, 0].isnan(), nan)
    assert torch.allclose(out[0, 0][~nan], ref[0, 0][~nan], atol=1e-5)


def _step_sums(b, t, c, h, w, layout, dtype, device, seed=1):
    """Sums of t steps as (B, T, 9*C, h, w) in one of the layouts the op reads
    (conftest.step_maps)."""
    return step_maps(b, t, (9 * c, h, w), layout, dtype, device, seed)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("layout", ["bt", "tb", "nchw"])
@pytest.mark.parametrize("b, t, c, k", [(1, 5, 32, 2), (2, 3, 20, 3), (3, 1, 16, 1)])
def test_steps_equal_one_step_calls(device, dtype, layout, b, t, c, k):
    """(B, T, ...) sums: step t has the bits of the one-step op on sums[:, t], whatever the
    order of the maps in memory, and the reference's value within the table."""
    h, w, s = 3, 5, 4
    sums = _step_sums(b, t, c, h, w, layout, dtype, device)
    g = torch.Generator().manual_seed(2)
    base = torch.randn(b, c, h * s, w * s, generator=g).to(device, dtype).contiguous(
        memory_format=torch.channels_last)
    w2, b2 = torch.randn(k, c, generator=g).to(device), torch.randn(k, generator=g).to(device)
    out = fsd_tapsum_decode(sums, base, w2, b2, s, backend="native")
    assert out.shape == (b, t, k, h * s, w * s) and out.dtype == dtype and out.is_contiguous()
    for i in range(t):
        one = fsd_tapsum_decode(sums[:, i].contiguous(memory_format=torch.channels_last), base, w2,
                                b2, s, backend="native")
        assert torch.equal(out[:, i], one), i
    ref = fsd_tapsum_decode_reference(sums.double().cpu(), base.double().cpu(), w2.double().cpu(),
                                      b2.double().cpu(), s)
    err = (out.double().cpu() - ref).abs().max() / ref.abs().max()
    assert err <= TOL[dtype], err


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_matches_float64(capability):
    """The one-lane rows, the AVX2 and the AVX-512 rows (ATEN_CPU_CAPABILITY picks one; C = 7, 17,
    20, 40 leave tails of both widths; K = 9 two register chunks): the float64 cases, NaN, the
    stepped calls."""
    run_under_capability(capability, """
        import itertools, torch
        import test_fsd_tapsum_decode as t
        for dtype in t.TOL:
            for case in [(1, 32, 8, 8, 2, 4), (2, 20, 5, 7, 3, 4), (1, 17, 3, 4, 1, 2),
                         (1, 40, 2, 3, 9, 3), (1, 7, 1, 1, 2, 4)]:
                t.test_matches_float64("cpu", dtype, *case)
            for layout, case in itertools.product(["bt", "nchw"], [(1, 5, 32, 2), (2, 3, 20, 3)]):
                t.test_steps_equal_one_step_calls("cpu", dtype, layout, *case)
        for dtype in (torch.bfloat16, torch.float16):
            t.test_half_sums_within_twice_plain_pytorch("cpu", dtype)
        for w in (2, 20):
            t.test_nan_stays_in_its_pixels(w)
        print("ok")
    """)


def test_empty_and_opcheck():
    out = fsd_tapsum_decode(torch.zeros(0, 18, 2, 2), torch.zeros(0, 2, 4, 4), torch.zeros(1, 2),
                            torch.zeros(1), 2, backend="native")
    assert out.shape == (0, 1, 4, 4)
    hid, w3, base, w2, b2 = _case(1, 4, 2, 2, 3, 2, 2)
    torch.library.opcheck(torch.ops.priormotion.fsd_tapsum_decode.default,
                          (_sums(hid, w3).float(), base.float(), w2.float(), b2.float(), 2))
    sums = _step_sums(1, 3, 4, 2, 3, "tb", torch.float32, "cpu")
    torch.library.opcheck(torch.ops.priormotion.fsd_tapsum_decode.default,
                          (sums, base.float(), w2.float(), b2.float(), 2))
    empty = fsd_tapsum_decode(sums[:, :0], base.float(), w2.float(), b2.float(), 2, backend="native")
    assert empty.shape == (1, 0, 2, 4, 6)
    assert fsd_tapsum_decode_reference(sums[:, :0], base.float(), w2.float(), b2.float(), 2).shape == \
        (1, 0, 2, 4, 6)


@pytest.mark.parametrize("call, match", [
    (lambda: fsd_tapsum_decode(torch.zeros(1, 2, 17, 2, 2), torch.zeros(1, 2, 4, 4),
                               torch.zeros(1, 2), torch.zeros(1), 2), r"or \(B, T, 18, 2, 2\) for T steps"),
    (lambda: fsd_tapsum_decode(torch.zeros(2, 18, 2, 2), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                               torch.zeros(1), 2), "sums must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 3, 3), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                               torch.zeros(1), 2), "sums must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 2, 2, 18, 2, 2), torch.zeros(1, 2, 4, 4),
                               torch.zeros(1, 2), torch.zeros(1), 2), "sums must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 4, 4), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                               torch.zeros(1), 1), "scale must be >= 2"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 2, 2), torch.zeros(1, 2, 5, 4), torch.zeros(1, 2),
                               torch.zeros(1), 2), "base must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 2, 2), torch.zeros(1, 2, 4, 4), torch.zeros(1, 3),
                               torch.zeros(1), 2), "weight must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 2, 2), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2),
                               torch.zeros(2), 2), "bias must be"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 2, 2).half(), torch.zeros(1, 2, 4, 4).bfloat16(),
                               torch.zeros(1, 2), torch.zeros(1), 2), "sums must be float32 or base's dtype"),
    (lambda: fsd_tapsum_decode(torch.zeros(1, 18, 2, 2), torch.zeros(1, 2, 4, 4, dtype=torch.int32),
                               torch.zeros(1, 2), torch.zeros(1), 2), "base must be float32"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("c, k", [(32, 2), (16, 1), (24, 3), (32, 4), (20, 2), (32, 5)])
def test_cuda_vector_path_equals_the_generic_path(monkeypatch, dtype, c, k):
    """The 16-byte-vector kernel (sums in base's dtype, C a multiple of the vector, K <= 4) gives
    the generic kernel's bits; other shapes run the generic kernel (PRIORMOTION_FSD_DECODE_SCALAR
    forces it); both agree with the CPU kernel within rounding of the 1x1."""
    hid, w3, base, w2, b2 = _case(2, c, 6, 9, 7, k, 4, seed=5)
    cl = lambda t: t.to("cuda", dtype).contiguous(memory_format=torch.channels_last)  # noqa: E731
    args = (cl(_sums(hid, w3)), cl(base), w2.float().cuda(), b2.float().cuda(), 4)
    fast = fsd_tapsum_decode(*args, backend="native")
    monkeypatch.setenv("PRIORMOTION_FSD_DECODE_SCALAR", "1")
    slow = fsd_tapsum_decode(*args, backend="native")
    assert torch.equal(fast, slow)
    cpu = fsd_tapsum_decode(*(a.cpu() for a in args[:4]), 4, backend="native")
    tol = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}[dtype]
    assert (fast.cpu().double() - cpu.double()).abs().max() <= tol * cpu.double().abs().max()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("layout", ["bt", "tb"])
@pytest.mark.parametrize("b, t, c, h, w, k", [(1, 20, 32, 16, 16, 2), (2, 7, 32, 3, 5, 2),
                                              (1, 20, 32, 64, 64, 2), (2, 3, 24, 3, 5, 3)])
def test_cuda_steps_vector_path_equals_the_generic_path(monkeypatch, dtype, layout, b, t, c, h, w, k):
    """Several steps per thread (the base run kept in registers for C = 32) and one step per
    thread (small maps) give the generic kernel's bits, step by step."""
    s = 4
    sums = _step_sums(b, t, c, h, w, layout, dtype, "cuda", seed=7)
    g = torch.Generator().manual_seed(8)
    base = torch.randn(b, c, h * s, w * s, generator=g).to("cuda", dtype).contiguous(
        memory_format=torch.channels_last)
    w2, b2 = torch.randn(k, c, generator=g).cuda(), torch.randn(k, generator=g).cuda()
    fast = fsd_tapsum_decode(sums, base, w2, b2, s, backend="native")
    monkeypatch.setenv("PRIORMOTION_FSD_DECODE_SCALAR", "1")
    slow = fsd_tapsum_decode(sums, base, w2, b2, s, backend="native")
    assert torch.equal(fast, slow)
    one = fsd_tapsum_decode(sums[:, t - 1].contiguous(memory_format=torch.channels_last), base, w2,
                            b2, s, backend="native")
    assert torch.equal(fast[:, t - 1], one)
