# SPDX-License-Identifier: Apache-2.0
"""motion_outputs: native kernels vs the plain PyTorch reference (bit-exact: float32 copies and
motion_postprocess's float64 rules), fresh outputs, NaN rules, bad input."""
import pytest
import torch

from conftest import DEVICES
from test_motion_postprocess import make  # the same random heads
from priormotion_rt.ops import (motion_outputs, motion_outputs_reference, motion_postprocess,
                                motion_postprocess_reference)

DTYPES = [torch.float64, torch.float32, torch.float16, torch.bfloat16]


def engine_layout(b, t, h, w, dtype, device, seed=0):
    """As the PriorMotion engine hands them over: logits as channel slices of one channels-last
    (B, 8, H, W) head output, increments (B, T, 2, H, W) contiguous."""
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(b, 8, h, w, generator=g).to(dtype).to(device, memory_format=torch.channels_last)
    inc = (torch.randn(b, t, 2, h, w, generator=g) * (0.6 / t)).to(dtype).to(device)
    return inc, y[:, :5], y[:, 5:7]


def check(got, want):
    names = ("increments", "class_logits", "state_logits", "displacement", "keep_mask")
    for name, a, b in zip(names, got, want):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.is_contiguous(), name
        assert torch.equal(a, b), name


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(1, 20, 1, 1), (2, 20, 9, 13), (1, 1, 4, 4), (3, 7, 16, 5)])
def test_matches_reference_exactly(device, dtype, shape):
    b, t, h, w = shape
    args = make(b, t, h, w, dtype=dtype, device=device)
    got = motion_outputs(*args, 0.2, backend="native")
    check(got, motion_outputs_reference(*args, 0.2))
    assert got[4].any() or b * h * w < 4


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_engine_layout_equals_motion_postprocess(device, dtype):
    """The engines' strided inputs: the same bits as motion_postprocess and the casts."""
    inc, cls, st = engine_layout(1, 20, 32, 40, dtype, device, seed=3)
    got = motion_outputs(inc, cls, st, 0.2, backend="native")
    disp, keep = motion_postprocess(inc, cls, st, 0.2, backend="native")
    check(got, (inc.float().contiguous(), cls.float().contiguous(), st.float().contiguous(), disp, keep))
    assert keep.any()


@pytest.mark.parametrize("device", DEVICES)
def test_outputs_are_fresh_even_for_float32_inputs(device):
    args = make(1, 20, 6, 6, dtype=torch.float32, device=device)
    got = motion_outputs(*args, backend="native")
    inputs = {a.untyped_storage().data_ptr() for a in args}
    assert not inputs & {o.untyped_storage().data_ptr() for o in got}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_nan_and_threshold_rules(device, dtype):
    """NaN class logit at 0 -> background; NaN state logit at 1 -> moving; a NaN increment gives
    a NaN norm (not kept); |d| == threshold is not kept: as the reference, copied as given."""
    inc, cls, st = make(1, 20, 2, 4, dtype=dtype, device=device, seed=5)
    inc[0, :, 0] = 0.05
    inc[0, :, 1] = 0.0
    cls[0, 1], cls[0, 0] = 5.0, -5.0
    st[0, 1], st[0, 0] = 5.0, -5.0
    cls[0, 0, 0, 0] = float("nan")
    st[0, 0, 0, 1], st[0, 1, 0, 1] = 9.0, float("nan")
    inc[0, 3, 1, 0, 2] = float("nan")
    inc[0, :, 0, 0, 3] = 0.0
    inc[0, 0, 0, 0, 3] = 0.25
    got = motion_outputs(inc, cls, st, 0.25, backend="native")
    want = motion_outputs_reference(inc, cls, st, 0.25)
    for a, b in zip(got, want):
        assert torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num())
    assert got[4][0, 0].tolist() == [False, True, False, False]


@pytest.mark.parametrize("device", DEVICES)
def test_empty_inputs(device):
    got = motion_outputs(*make(0, 20, 4, 4, device=device), backend="native")
    assert got[0].shape == (0, 20, 2, 4, 4) and got[3].shape == (0, 20, 2, 4, 4)
    assert got[1].shape == (0, 5, 4, 4) and got[4].shape == (0, 4, 4)


def test_opcheck():
    for dtype in (torch.float32, torch.bfloat16):
        torch.library.opcheck(torch.ops.priormotion.motion_outputs, (*make(2, 20, 5, 7, dtype=dtype), 0.2))


@pytest.mark.cuda
def test_cuda_opcheck():
    torch.library.opcheck(torch.ops.priormotion.motion_outputs,
                          (*make(1, 20, 5, 7, dtype=torch.float16, device="cuda"), 0.2))


@pytest.mark.parametrize("bad, match", [
    (lambda i, c, s: (i[0], c, s), r"increments must be \(B, T, 2, H, W\)"),
    (lambda i, c, s: (i.int(), c, s), r"increments must be float64, float32"),
    (lambda i, c, s: (i, c[:, :1], s), r"class_logits must be \(B, C>=2, H, W\)"),
    (lambda i, c, s: (i, c, s[:, :1]), r"state_logits must be \(B, 2, H, W\)"),
    (lambda i, c, s: (i, c.half(), s), r"must share one dtype"),
])
def test_bad_inputs(bad, match):
    with pytest.raises(RuntimeError, match=match):
        motion_outputs(*bad(*make(2, 20, 4, 4)), backend="native")


@pytest.mark.cuda
def test_cuda_bad_devices():
    inc, cls, st = make(1, 20, 4, 4)
    with pytest.raises(RuntimeError, match="must be on one device"):
        motion_outputs(inc.cuda(), cls, st, backend="native")


@pytest.mark.parametrize("thr", [float("nan"), -1.0])
def test_bad_threshold(thr):
    with pytest.raises(RuntimeError, match="threshold must be finite and >= 0"):
        motion_outputs(*make(1, 2, 2, 2), threshold=thr, backend="native")


def test_reference_is_motion_postprocess_reference():
    args = make(1, 20, 5, 5, dtype=torch.float16)
    ref = motion_outputs_reference(*args)
    disp, keep = motion_postprocess_reference(*args)
    assert torch.equal(ref[3], disp) and torch.equal(ref[4], keep)
