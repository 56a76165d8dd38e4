# SPDX-License-Identifier: Apache-2.0
"""upsample_concat: exact against its reference (both halves are copies of input values)."""
import pytest
import torch

from priormotion_rt.ops import upsample_concat, upsample_concat_reference

from conftest import DEVICES, ISA_CAPABILITIES, run_under_capability

DTYPES = [torch.float32, torch.bfloat16, torch.float16]
CL = torch.channels_last


def _same(a, b):
    return torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b, cl, cs, h, w, scale, frames", [
    (1, 64, 32, 16, 16, 2, 5),   # STPN 8_1 shape class (small grid)
    (2, 3, 5, 7, 5, 3, 2),       # odd sizes, odd channels (vector tails)
    (1, 40, 17, 4, 6, 2, 1),     # plain skip
    (1, 0, 4, 4, 4, 2, 3),       # no low half
    (1, 4, 0, 4, 4, 4, 1),       # no skip half
    (2, 16, 16, 3, 3, 1, 70),    # scale 1, many frames
])
def test_matches_reference(device, dtype, b, cl, cs, h, w, scale, frames):
    g = torch.Generator().manual_seed(0)
    low = torch.randn(b, cl, h, w, generator=g).to(device, dtype)
    skip = torch.randn(b * frames, cs, h * scale, w * scale, generator=g).to(device, dtype)
    out = upsample_concat(low, skip, scale, frames, backend="native")
    assert out.shape == (b, cl + cs, h * scale, w * scale) and out.dtype == dtype
    assert out.is_contiguous(memory_format=CL)
    assert _same(out, upsample_concat_reference(low, skip, scale, frames))


def test_nan_propagates_like_amax():
    skip = torch.zeros(3, 20, 4, 4)
    skip[0, 3, 1, 1] = float("nan")   # first frame NaN
    skip[2, 17, 2, 3] = float("nan")  # last frame NaN (vector tail lane)
    skip[1, 5, 0, 0] = float("inf")
    low = torch.randn(1, 2, 2, 2)
    out = upsample_concat(low, skip, 2, 3, backend="native")
    ref = upsample_concat_reference(low, skip, 2, 3)
    assert _same(out, ref) and out[0, 2 + 3, 1, 1].isnan() and out[0, 2 + 17, 2, 3].isnan()


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_matches_the_reference(capability):
    """The max over frames in scalar, AVX2 and AVX-512 code (ATEN_CPU_CAPABILITY picks one):
    every reference case (channel tails of both widths), NaN and inf, strided inputs."""
    run_under_capability(capability, """
        import itertools, torch
        import test_upsample_concat as t
        cases = [(1, 64, 32, 16, 16, 2, 5), (2, 3, 5, 7, 5, 3, 2), (1, 40, 17, 4, 6, 2, 1),
                 (1, 0, 4, 4, 4, 2, 3), (1, 4, 0, 4, 4, 4, 1), (2, 16, 16, 3, 3, 1, 70),
                 (1, 8, 12, 4, 4, 2, 3)]
        for dtype, case in itertools.product(t.DTYPES, cases):
            t.test_matches_reference("cpu", dtype, *case)
        t.test_nan_propagates_like_amax()
        t.test_strided_inputs_are_read_correctly()
        print("ok")
    """)


def test_strided_inputs_are_read_correctly():
    low = torch.randn(1, 8, 6, 6).transpose(2, 3)  # not channels-last dense
    skip = torch.randn(2, 5, 12, 14)[..., 1:-1]  # NCHW, a spatial slice
    assert _same(upsample_concat(low, skip, 2, 2, backend="native"),
                 upsample_concat_reference(low, skip, 2, 2))
    skip_cl = torch.randn(2, 5, 12, 12).contiguous(memory_format=CL)[:, 1:4]  # channel slice
    assert _same(upsample_concat(low, skip_cl, 2, 2, backend="native"),
                 upsample_concat_reference(low, skip_cl, 2, 2))


def test_empty_batch():
    out = upsample_concat(torch.zeros(0, 4, 3, 3), torch.zeros(0, 2, 6, 6), 2, 3, backend="native")
    assert out.shape == (0, 6, 6, 6)


def test_opcheck_and_compile():
    low, skip = torch.randn(1, 4, 3, 3), torch.randn(2, 3, 6, 6)
    torch.library.opcheck(torch.ops.priormotion.upsample_concat.default, (low, skip, 2, 2))
    fn = torch.compile(lambda a, b: upsample_concat(a, b, 2, 2, backend="native"), fullgraph=True)
    assert _same(fn(low, skip), upsample_concat_reference(low, skip, 2, 2))


@pytest.mark.parametrize("call, match", [
    (lambda: upsample_concat(torch.zeros(1, 2, 3), torch.zeros(1, 2, 6, 6)), "low must be"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 5, 6)), "skip must be"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3), torch.zeros(3, 2, 6, 6), 2, 2), "skip must be"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 6, 6).double()), "dtype"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 6, 6), 0), "scale must"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 6, 6), 2, 0),
     "skip_frames must"),
    (lambda: upsample_concat(torch.zeros(1, 2, 3, 3, dtype=torch.int32),
                             torch.zeros(1, 2, 6, 6, dtype=torch.int32), backend="native"),
     "low must be float32"),
])
def test_bad_inputs(call, match):
    with pytest.raises(RuntimeError, match=match):
        call()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("cl, cs, frames", [(64, 32, 5), (32, 16, 1), (16, 8, 3), (12, 8, 2), (64, 20, 5)])
def test_cuda_vector_path_equals_the_scalar_path(monkeypatch, dtype, cl, cs, frames):
    """The 16-byte-vector kernel (Cl and Cs whole vectors) gives the scalar kernel's bits, NaN
    included; other shapes run the scalar kernel (PRIORMOTION_UPSAMPLE_CONCAT_SCALAR forces it)."""
    g = torch.Generator().manual_seed(7)
    mf = torch.channels_last
    low = torch.randn(2, cl, 9, 11, generator=g).to("cuda", dtype).contiguous(memory_format=mf)
    skip = torch.randn(2 * frames, cs, 18, 22, generator=g)
    skip[1, 3, 4, 5] = float("nan")
    skip = skip.to("cuda", dtype).contiguous(memory_format=mf)
    fast = upsample_concat(low, skip, 2, frames, backend="native")
    monkeypatch.setenv("PRIORMOTION_UPSAMPLE_CONCAT_SCALAR", "1")
    slow = upsample_concat(low, skip, 2, frames, backend="native")
    assert _same(fast, slow) and fast.isnan().any()
    assert _same(fast.cpu(), upsample_concat_reference(low.cpu(), skip.cpu(), 2, frames))
