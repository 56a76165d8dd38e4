# SPDX-License-Identifier: Apache-2.0
"""occupancy_conv: the sparse first convolution equals the dense one on 0/1 grids."""
import pytest
import torch

from priormotion_rt.ops import occupancy_conv, occupancy_conv_reference

from conftest import DEVICES, ISA_CAPABILITIES, run_under_capability

TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 1e-3}  # relative to max |out|


def _case(b, t, h, w, z, c, density, seed=0):
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand(b, t, h, w, z, generator=g) < density
    return bev, torch.randn(c, z, 3, 3, generator=g), torch.randn(c, generator=g)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("b, t, h, w, z, c, density", [
    (1, 5, 32, 32, 13, 32, 0.02),  # MotionNet's layer, sparse like LiDAR
    (2, 3, 7, 9, 13, 17, 0.5),     # dense, odd sizes and channels
    (1, 1, 1, 1, 16, 8, 1.0),      # a 1x1 grid, all 16 bins set
    (1, 2, 4, 5, 1, 3, 0.3),       # one bin
])
@pytest.mark.parametrize("relu", [True, False])
def test_matches_dense_convolution(device, dtype, b, t, h, w, z, c, density, relu):
    bev, wt, bias = _case(b, t, h, w, z, c, density)
    out = occupancy_conv(bev.to(device), wt.to(device), bias.to(device), relu, dtype,
                         backend="native")
    assert out.shape == (b * t, c, h, w) and out.dtype == dtype
    assert out.is_contiguous(memory_format=torch.channels_last)
    truth = occupancy_conv_reference(bev, wt, bias, relu, torch.float64)
    err = (out.cpu().double() - truth).abs().max() / truth.abs().max().clamp_min(1)
    assert err <= TOL[dtype]


@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("c", [8, 16, 24, 32, 40, 48, 56, 64])
@pytest.mark.parametrize("relu", [True, False])
def test_cpu_vector_rows_equal_the_scalar_path_bit_for_bit(dtype, c, relu):
    """On an AVX-512 CPU, Cout in {16, 32, 48, 64} runs the 16-lane rows, on an AVX2 one Cout a
    multiple of 8 up to 64 the 8-lane rows; other Cout the scalar path. Output channels are
    independent and each lane adds in the scalar order, so the op on all c channels must equal,
    bit for bit, the op on channel slices of scalar widths (9 and c - 9, or 3 and 5), concatenated. Weights with inf and -inf make NaN and infinite sums; negative sums and -0 test
    the ReLU; 0.5 density makes most windows non-empty, and a zeroed corner keeps empty ones."""
    bev, wt, bias = _case(1, 3, 12, 19, 13, c, 0.5, seed=c)
    bev[:, :, :4, :5] = False
    wt[1, 3, 1, 1], wt[2, 4, 0, 2], wt[2, 5, 2, 0] = float("inf"), float("inf"), float("-inf")
    bias[0] = -0.0
    wt[0] = -0.0  # channel 0: sums of -0, i.e. ReLU(-0) -> +0
    whole = occupancy_conv(bev, wt, bias, relu, dtype, backend="native")
    k = 9 if c > 9 else 3
    parts = torch.cat([occupancy_conv(bev, wt[:k], bias[:k], relu, dtype, backend="native"),
                       occupancy_conv(bev, wt[k:], bias[k:], relu, dtype, backend="native")], 1)
    assert whole.isnan().any() and whole.isinf().any()
    bits = {torch.float32: torch.int32, torch.bfloat16: torch.int16, torch.float16: torch.int16}[dtype]
    assert torch.equal(whole.contiguous().view(bits), parts.contiguous().view(bits))


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_matches_the_dense_convolution(capability):
    """The scalar, AVX2 and AVX-512 passes (ATEN_CPU_CAPABILITY picks them): the dense-convolution
    cases (Z = 13, 16 and 1 bins: the masks' loads near the grid's end) and the bit-for-bit rows."""
    run_under_capability(capability, """
        import itertools, torch
        import test_occupancy_conv as t
        cases = [(1, 5, 32, 32, 13, 32, 0.02), (2, 3, 7, 9, 13, 17, 0.5), (1, 1, 1, 1, 16, 8, 1.0),
                 (1, 2, 4, 5, 1, 3, 0.3), (1, 2, 5, 3, 13, 24, 0.9)]
        for dtype, case, relu in itertools.product(t.TOL, cases, (True, False)):
            t.test_matches_dense_convolution("cpu", dtype, *case, relu)
        for dtype, c in itertools.product(t.TOL, (8, 24, 32, 64)):
            t.test_cpu_vector_rows_equal_the_scalar_path_bit_for_bit(dtype, c, True)
        t.test_uint8_nonzero_is_occupied_and_no_bias()
        t.test_empty_grid_gives_act_bias()
        print("ok")
    """)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", list(TOL))
@pytest.mark.parametrize("b, t, h, w, c, density", [
    (1, 5, 64, 64, 32, 0.02),  # MotionNet's layer
    (2, 3, 21, 45, 96, 0.3),   # partial 8 x 32 tiles; the largest Cout whose table fits
])
@pytest.mark.parametrize("relu", [True, False])
def test_cuda_tiled_kernel_equals_the_per_element_kernel(dtype, b, t, h, w, c, density, relu):
    """Both CUDA kernels add the bias, then the set voxels' weights tap-major and bin-ascending,
    in fp32, and round once. Cout % 8 == 0 runs the tiled kernel, other Cout the per-element one,
    and output channels are independent: the op on all c channels must equal, bit for bit, the op
    on slices of 9 and c - 9 channels, concatenated (NaN and infinite sums included). Against the
    CPU (its own sum order) within the tolerance, with the same NaN and infinity pattern."""
    bev, wt, bias = _case(b, t, h, w, 13, c, density, seed=c)
    bev[:, :, :3, :4] = False  # some empty windows
    wt[1, 3, 1, 1], wt[2, 4, 0, 2], wt[2, 5, 2, 0] = float("inf"), float("inf"), float("-inf")
    bias[0], wt[0] = -0.0, -0.0
    g = [x.cuda() for x in (bev, wt, bias)]
    whole = occupancy_conv(g[0], g[1], g[2], relu, dtype, backend="native")
    parts = torch.cat([occupancy_conv(g[0], g[1][:9], g[2][:9], relu, dtype, backend="native"),
                       occupancy_conv(g[0], g[1][9:], g[2][9:], relu, dtype, backend="native")], 1)
    assert whole.is_contiguous(memory_format=torch.channels_last) and whole.shape == (b * t, c, h, w)
    bits = {torch.float32: torch.int32, torch.bfloat16: torch.int16, torch.float16: torch.int16}[dtype]
    assert whole.isnan().any() and whole.isinf().any()
    assert torch.equal(whole.contiguous().view(bits), parts.contiguous().view(bits))
    cpu = occupancy_conv(bev, wt, bias, relu, dtype, backend="native")
    gpu = whole.cpu()
    assert torch.equal(gpu.isnan(), cpu.isnan()) and torch.equal(gpu.isinf(), cpu.isinf())
    ok = torch.isfinite(cpu)
    err = (gpu[ok].double() - cpu[ok].double()).abs().max() / cpu[ok].double().abs().max()
    assert err <= TOL[dtype]


def test_uint8_nonzero_is_occupied_and_no_bias():
    bev, wt, _ = _case(1, 2, 6, 6, 13, 4, 0.2)
    as_u8 = bev.to(torch.uint8) * 7  # any nonzero value counts as occupied
    a = occupancy_conv(as_u8, wt, None, False, backend="native")
    b = occupancy_conv(bev, wt, None, False, backend="native")
    assert torch.equal(a, b)
    assert torch.allclose(a.double(), occupancy_conv_reference(bev, wt, None, False, torch.float64),
                          atol=1e-5)


def test_empty_grid_gives_act_bias():
    bev, wt, bias = _case(1, 1, 3, 4, 13, 5, 0.0)
    out = occupancy_conv(bev, wt, bias, True, backend="native")
    assert torch.equal(out, bias.relu().view(1, 5, 1, 1).expand(1, 5, 3, 4))
    assert occupancy_conv(torch.zeros(0, 5, 3, 4, 13, dtype=torch.bool), wt, bias, True,
                          backend="native").shape == (0, 5, 3, 4)


def test_strided_bev_and_opcheck():
    bev, wt, bias = _case(1, 5, 6, 8, 13, 4, 0.1)
    strided = bev.transpose(2, 3).contiguous().transpose(2, 3)  # same values, other strides
    assert torch.equal(occupancy_conv(strided, wt, bias, True, backend="native"),
                       occupancy_conv(bev, wt, bias, True, backend="native"))
    torch.library.opcheck(torch.ops.priormotion.occupancy_conv.default,
                          (bev, wt, bias, True, torch.float32))


@pytest.mark.parametrize("call, match", [
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4), torch.zeros(2, 1, 3, 3), None), "bev must be"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 17, dtype=torch.bool), torch.zeros(2, 17, 3, 3),
                            None), "height bins"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 13, dtype=torch.float32),
                            torch.zeros(2, 13, 3, 3), None), "bool or uint8"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 13, dtype=torch.bool), torch.zeros(2, 12, 3, 3),
                            None), "weight must be"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 13, dtype=torch.bool),
                            torch.zeros(2, 13, 3, 3).double(), None), "weight must be float32"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 13, dtype=torch.bool), torch.zeros(2, 13, 3, 3),
                            torch.zeros(3)), "bias must be"),
    (lambda: occupancy_conv(torch.zeros(1, 5, 4, 4, 13, dtype=torch.bool), torch.zeros(2, 13, 3, 3),
                            None, True, torch.int32), "dtype must be"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()
