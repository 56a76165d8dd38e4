# SPDX-License-Identifier: Apache-2.0
"""occupancy_stem: MotionNet's conv_pre_1 + conv_pre_2 (fused on CUDA) against its float64
reference and against the two layers run separately."""
import pytest
import torch

from priormotion_rt.ops import occupancy_stem, occupancy_stem_reference
from priormotion_rt.ops.occupancy_stem import occupancy_stem_unfused

from conftest import DEVICES

# Max |out - reference| relative to max |reference|: fp32 is the sum order only; fp16/bf16 one
# rounding of the output (the reference rounds x1 and the weights exactly as the op does).
TOL = {torch.float32: 1e-5, torch.bfloat16: 8e-3, torch.float16: 1e-3}


def _case(b, t, h, w, z, c1, c2, density, seed=0):
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand(b, t, h, w, z, generator=g) < density
    w1 = torch.randn(c1, z, 3, 3, generator=g) / 4
    w2 = torch.randn(c2, c1, 3, 3, generator=g) / 12
    return bev, w1, torch.randn(c1, generator=g) / 4, w2, torch.randn(c2, generator=g) / 4


def _err(out, truth):
    return ((out.cpu().double() - truth.double()).abs().max() / truth.double().abs().max()).item()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("b, t, h, w, c1, c2, density", [
    (1, 5, 48, 64, 32, 32, 0.02),  # MotionNet's layers (CUDA fp16/bf16: the fused kernel)
    (2, 3, 21, 45, 32, 32, 0.3),   # partial 16 x 16 tiles, several frames
    (1, 2, 1, 1, 32, 32, 1.0),     # one pixel: every tap but the centre is padding
    (1, 2, 17, 9, 16, 24, 0.2),    # other channels: the composite
])
def test_matches_the_reference(device, dtype, b, t, h, w, c1, c2, density):
    bev, w1, b1, w2, b2 = _case(b, t, h, w, 13, c1, c2, density)
    args = [x.to(device) for x in (bev, w1, b1, w2, b2)]
    out = occupancy_stem(*args, dtype, backend="native")
    assert out.shape == (b * t, c2, h, w) and out.dtype == dtype and out.device.type == device
    assert out.is_contiguous(memory_format=torch.channels_last)
    assert _err(out, occupancy_stem_reference(bev, w1, b1, w2, b2, torch.float64)) <= 2 * TOL[dtype]
    assert _err(out, occupancy_stem_reference(bev, w1, b1, w2, b2, dtype)) <= TOL[dtype]


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_fused_equals_the_two_layers(dtype):
    """The fused kernel's x1 is occupancy_conv's, bit for bit, so it differs from the unfused
    layers (occupancy_conv + cuDNN) only in conv_pre_2's sum order: within one output rounding."""
    bev, w1, b1, w2, b2 = (x.cuda() for x in _case(1, 5, 64, 96, 13, 32, 32, 0.05, seed=3))
    fused = occupancy_stem(bev, w1, b1, w2, b2, dtype, backend="native")
    two = occupancy_stem_unfused(bev, w1, b1, w2, b2, dtype)
    assert _err(fused, two.cpu()) <= TOL[dtype]


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("b, t, h, w, density, bias", [
    (1, 5, 64, 96, 0.02, True),   # sparse, as a LiDAR frame: most pixels take relu(b1)
    (2, 3, 21, 45, 0.3, True),    # partial tiles, most pixels listed
    (1, 2, 40, 40, 1.0, False),   # every voxel set: every inside pixel listed; no biases
    (1, 1, 33, 17, 0.0, True),    # nothing set: no pixel listed
])
def test_listed_x1_equals_the_dense_pass(monkeypatch, dtype, b, t, h, w, density, bias):
    """The listed pass (the default; $PRIORMOTION_STEM_X1=dense turns it off) sums only the pixels
    with a set voxel around them and copies relu(b1) to the rest: the same sums in the same order,
    so the same bits as the dense pass."""
    bev, w1, b1, w2, b2 = (x.cuda() for x in _case(b, t, h, w, 13, 32, 32, density, seed=7))
    if not bias:
        b1 = b2 = None
    else:
        b1[3] = -1.0  # a negative bias: relu(b1) is 0 in that channel
    run = lambda: occupancy_stem(bev, w1, b1, w2, b2, dtype, backend="native")  # noqa: E731
    monkeypatch.setenv("PRIORMOTION_STEM_X1", "dense")
    dense = run()
    monkeypatch.setenv("PRIORMOTION_STEM_X1", "listed")
    listed = run()
    assert torch.equal(listed.view(torch.int16), dense.view(torch.int16))
    assert _err(listed, occupancy_stem_reference(bev.cpu(), w1.cpu(), None if b1 is None else b1.cpu(),
                                                 w2.cpu(), None if b2 is None else b2.cpu(),
                                                 torch.float64)) <= 2 * TOL[dtype]


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("b, t, h, w, z, density, x1", [
    (1, 5, 64, 96, 13, 0.02, "listed"),  # a LiDAR-like frame, MotionNet's 13 bins
    (2, 3, 21, 45, 13, 0.3, "listed"),   # partial tiles; the grid's size is not a multiple of 16
    (2, 3, 21, 45, 13, 0.3, "dense"),    # (its last chunk is read in part)
    (1, 2, 40, 40, 16, 1.0, "listed"),   # 16 bins: the widest rows
    (1, 3, 33, 17, 7, 0.2, "listed"),    # 7 bins: rows of every 16-byte phase
    (1, 1, 16, 16, 13, 0.0, "listed"),   # one tile, nothing set
])
def test_prefetched_rows_equal_the_direct_loads(monkeypatch, dtype, b, t, h, w, z, density, x1):
    """$PRIORMOTION_STEM_PREFETCH=1 stages each tile's cell rows by cp.async (16-byte chunks from
    any phase, zero-filled past the grid's ends) and builds the masks from shared memory: the
    same masks, so the same bits as the direct byte loads; a grid view at an odd address takes the
    direct loads."""
    bev, w1, b1, w2, b2 = (x.cuda() for x in _case(b, t, h, w, z, 32, 32, density, seed=8))
    monkeypatch.setenv("PRIORMOTION_STEM_X1", x1)
    run = lambda grid: occupancy_stem(grid, w1, b1, w2, b2, dtype, backend="native")  # noqa: E731
    monkeypatch.setenv("PRIORMOTION_STEM_PREFETCH", "0")
    direct = run(bev)
    monkeypatch.setenv("PRIORMOTION_STEM_PREFETCH", "1")
    prefetched = run(bev)
    assert torch.equal(prefetched.view(torch.int16), direct.view(torch.int16))
    odd = torch.empty(bev.numel() + 1, dtype=torch.uint8, device="cuda")[1:].view(bev.shape)
    odd.copy_(bev)  # contiguous, at an odd address
    assert torch.equal(run(odd).view(torch.int16), direct.view(torch.int16))
    assert _err(prefetched, occupancy_stem_reference(bev.cpu(), w1.cpu(), b1.cpu(), w2.cpu(), b2.cpu(),
                                                     torch.float64)) <= 2 * TOL[dtype]


@pytest.mark.cuda
def test_fused_no_bias_nan_and_uint8():
    """No biases; a NaN weight gives NaN exactly where it is read (the ReLU keeps NaN); uint8
    values > 1 count as occupied."""
    bev, w1, _, w2, _ = _case(1, 2, 32, 32, 13, 32, 32, 0.05, seed=4)
    w2[5, 7, 1, 1] = float("nan")  # channel 5 reads x1 channel 7 at the centre tap
    out = occupancy_stem(bev.cuda(), w1.cuda(), None, w2.cuda(), None, torch.float16, backend="native")
    ref = occupancy_stem_reference(bev, w1, None, w2, None, torch.float16)
    assert torch.equal(out.isnan().cpu(), ref.isnan())
    assert out.isnan().any()
    as_u8 = occupancy_stem((bev.to(torch.uint8) * 9).cuda(), w1.cuda(), None, w2.cuda(), None,
                           torch.float16, backend="native")
    assert torch.equal(as_u8.cpu().view(torch.int16), out.cpu().view(torch.int16))


@pytest.mark.cuda
@pytest.mark.parametrize("prefetch", ["0", "1"])
def test_fused_in_a_cuda_graph(monkeypatch, prefetch):
    monkeypatch.setenv("PRIORMOTION_STEM_PREFETCH", prefetch)
    bev, w1, b1, w2, b2 = (x.cuda() for x in _case(1, 5, 32, 32, 13, 32, 32, 0.05, seed=5))
    eager = occupancy_stem(bev, w1, b1, w2, b2, torch.float16, backend="native")
    g = torch.cuda.CUDAGraph()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        occupancy_stem(bev, w1, b1, w2, b2, torch.float16, backend="native")
        with torch.cuda.graph(g, stream=s):
            out = occupancy_stem(bev, w1, b1, w2, b2, torch.float16, backend="native")
    torch.cuda.current_stream().wait_stream(s)
    g.replay()
    torch.cuda.synchronize()
    assert torch.equal(out, eager)


@pytest.mark.parametrize("device", DEVICES)
def test_w2_in_the_dtype_equals_float32_w2(device):
    """The engine hands w2 over already in its dtype (channels-last): the same bits as float32 w2,
    which the op rounds to the dtype itself."""
    dtype = torch.float16 if device == "cuda" else torch.bfloat16
    bev, w1, b1, w2, b2 = (x.to(device) for x in _case(1, 2, 20, 36, 13, 32, 32, 0.05, seed=6))
    a = occupancy_stem(bev, w1, b1, w2, b2, dtype, backend="native")
    b = occupancy_stem(bev, w1, b1, w2.to(dtype).contiguous(memory_format=torch.channels_last), b2,
                       dtype, backend="native")
    assert torch.equal(a.cpu().view(torch.int16), b.cpu().view(torch.int16))


def test_empty_and_opcheck():
    bev, w1, b1, w2, b2 = _case(1, 2, 5, 6, 13, 4, 3, 0.2)
    assert occupancy_stem(bev[:0], w1, b1, w2, b2, backend="native").shape == (0, 3, 5, 6)
    torch.library.opcheck(torch.ops.priormotion.occupancy_stem.default,
                          (bev, w1, b1, w2, b2, torch.float32))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("make, match", [
    (lambda a: (a[0].float(), *a[1:]), "bool or uint8"),
    (lambda a: (a[0], a[1], a[2], a[3][:, :16], a[4]), "w2 must be"),
    (lambda a: (a[0], a[1], a[2], a[3].double(), a[4]), "w2 must be float32"),
    (lambda a: (a[0], a[1], a[2], a[3], a[4][:5]), "b2 must be"),
    (lambda a: (a[0], a[1][:, :12], a[2], a[3], a[4]), "weight must be"),
])
def test_bad_inputs_name_the_argument(device, make, match):
    args = [x.to(device) for x in _case(1, 2, 8, 8, 13, 32, 32, 0.1)]
    with pytest.raises(RuntimeError, match=match):
        occupancy_stem(*make(args), torch.float16 if device == "cuda" else torch.float32,
                       backend="native")


@pytest.mark.cuda
def test_weights_on_another_device_are_refused():
    bev, w1, b1, w2, b2 = _case(1, 2, 8, 8, 13, 32, 32, 0.1)
    with pytest.raises(RuntimeError, match="w2 must be float32 or .* on bev's device"):
        occupancy_stem(bev.cuda(), w1.cuda(), b1.cuda(), w2, b2.cuda(), torch.float16,
                       backend="native")
