# SPDX-License-Identifier: Apache-2.0
"""The CUDA engine's M0 pass (engine/cumulative_motion_cuda.cu, the CUDA default) on its own,
through the test hook _C._engine_cumulative_motion_cuda: the bits of ATen's cumsum(inc, 1,
float32) and its cast for the layouts the engine hands it (the motion channels 5..44 of the heads'
48-channel channels-last map, read in place by the run-per-cell kernel) and for others (the
generic kernel), and that the run-per-cell kernel is the one that runs on the engine's layout."""
import os

import pytest
import torch

from priormotion_rt import _native

CUDA = torch.cuda.is_available() and _native.available() and hasattr(
    _native._C, "_engine_cumulative_motion_cuda")
pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not CUDA, reason="needs a GPU and a CUDA build of the extension")]
CL = torch.channels_last
DTYPES = [torch.float32, torch.float16, torch.bfloat16]


def _under_sanitizer() -> bool:
    return any(k.startswith("NV_SANITIZER") for k in os.environ)


def _m0(inc, dtype, cells_last):
    return _native._C._engine_cumulative_motion_cuda(inc, torch.empty(0, dtype=dtype), cells_last)


def _heads(dtype, b=2, h=24, w=40, channels=48, seed=0):
    """A heads-like (B, channels, H, W) channels-last map on CUDA."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, channels, h, w, generator=g).to(dtype).cuda().contiguous(memory_format=CL)


def _kernels(fn):
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        out = fn()
        torch.cuda.synchronize()
    return [e.key for e in prof.key_averages()], out


def _check(inc, dtype, cells_last):
    m0f, m0 = _m0(inc, dtype, cells_last)
    ref = torch.cumsum(inc, 1, dtype=torch.float32)
    assert torch.equal(m0f, ref) and torch.equal(m0, ref.to(dtype))
    if cells_last:  # each cell's T * C values contiguous: a channels-last (B, T * C, H, W) view
        assert m0.reshape(m0.shape[0], -1, *m0.shape[3:]).is_contiguous(memory_format=CL)


@pytest.mark.parametrize("src", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("dst", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("cells_last", [True, False])
def test_the_heads_layout_runs_per_cell_with_atens_bits(src, dst, cells_last):
    """inc = channels 5..44 of the 48-channel heads map viewed (B, 20, 2, H, W): the run-per-cell
    kernel runs (not the generic one) and gives ATen's bits."""
    heads = _heads(src)
    inc = heads[:, 5:45].unflatten(1, (20, 2))
    assert inc.stride()[1:] == (2, 1, heads.shape[3] * 48, 48)
    names, _ = _kernels(lambda: _m0(inc, dst, cells_last))
    if not _under_sanitizer():  # (the sanitizer hides kernels from the profiler)
        assert any("cumulative_motion_cells_kernel" in n for n in names), names
        assert not any("cumulative_motion_kernel<" in n for n in names), names
    _check(inc, dst, cells_last)


@pytest.mark.parametrize("src", [torch.float32, torch.float16], ids=["float32", "float16"])
@pytest.mark.parametrize("case", ["dense-run", "motion-first", "misaligned", "offset-short",
                                  "contiguous", "steps-19"])
def test_other_layouts_give_atens_bits(src, case):
    """Layouts the run-per-cell kernel must not read as the heads' cells (the channels before the
    run missing, a cell not 16-byte aligned, NCHW, another step count) take the generic kernel or
    the dense-run form, with ATen's bits either way."""
    if case == "dense-run":  # (B, H, W, 20, 2) contiguous underneath: c0 = 0, cell = 40
        inc = _heads(src, channels=40).unflatten(1, (20, 2))
    elif case == "motion-first":  # 48-channel cells with the run at channel 0: no 5 channels before
        inc = _heads(src)[:, 0:40].unflatten(1, (20, 2))
    elif case == "misaligned":  # the cells start one element past a 16-byte boundary
        flat = torch.randn(2 * 24 * 40 * 48 + 1, device="cuda").to(src)
        heads = flat[1:].view(2, 24, 40, 48).permute(0, 3, 1, 2)
        inc = heads[:, 5:45].unflatten(1, (20, 2))
    elif case == "offset-short":  # the heads' layout, but the storage ends at the last run's end:
        # whole cells would be read past it (the run-per-cell kernel reads 16-byte vectors)
        cells = 2 * 24 * 40
        storage = torch.randn((cells - 1) * 48 + 45, device="cuda").to(src)
        inc = storage.as_strided((2, 20, 2, 24, 40), (24 * 40 * 48, 2, 1, 40 * 48, 48), 5)
    elif case == "contiguous":
        inc = torch.randn(2, 20, 2, 24, 40, device="cuda").to(src)
    else:
        inc = _heads(src)[:, 5:43].unflatten(1, (19, 2))
    for cells_last in (True, False):
        names, _ = _kernels(lambda: _m0(inc, torch.float16, cells_last))
        if case != "dense-run" and not _under_sanitizer():
            assert not any("cumulative_motion_cells_kernel" in n for n in names), names
        _check(inc, torch.float16, cells_last)


def _front(heads, dst, cells_last, cls=None, st=None):
    inc = heads[:, 5:45].unflatten(1, (20, 2))
    cls = heads[:, 0:5] if cls is None else cls
    st = heads[:, 45:47] if st is None else st
    return inc, cls, st, _native._C._engine_heads_front_cuda(inc, cls, st, torch.empty(0, dtype=dst),
                                                             cells_last)


@pytest.mark.parametrize("src", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("cells_last", [True, False])
@pytest.mark.parametrize("values", ["normal", "large", "nonfinite"])
def test_heads_front_softmaxes_have_atens_bits(src, cells_last, values):
    """The softmaxes of the class (channels 0..4) and state (45..46) logits in the M0 pass:
    probs = cat(softmax(cls, 1, float32), softmax(st, 1, float32)) with ATen's bits, also for
    logits large enough to overflow a plain exp and for NaN / +-inf (NaN in the same cells), and
    M0 as before; one kernel (the run-per-cell one) runs."""
    heads = _heads(src, seed=3)
    if values == "large":
        heads = (heads.float() * 30).to(src)
    elif values == "nonfinite":
        heads[0, 1, 2, 3] = float("nan")
        heads[1, 0, 4, 5] = float("inf")
        heads[0, 45, 6, 7] = float("-inf")
        heads[1, :5, 8, 9] = float("-inf")  # every class -inf: 0 / 0 in both
    dst = torch.float16
    names, (inc, cls, st, (probs, m0f, m0)) = _kernels(lambda: _front(heads, dst, cells_last))
    if not _under_sanitizer():
        assert sum("cumulative_motion_cells_kernel" in n for n in names) == 1, names
    ref = torch.cat([torch.softmax(cls, 1, dtype=torch.float32),
                     torch.softmax(st, 1, dtype=torch.float32)], 1)
    assert probs.shape == ref.shape and probs.is_contiguous()
    torch.testing.assert_close(probs, ref, rtol=0, atol=0, equal_nan=True)
    ref_m0 = torch.cumsum(inc, 1, dtype=torch.float32)
    torch.testing.assert_close(m0f, ref_m0, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(m0, ref_m0.to(dst), rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("case", ["other-map", "shifted", "states-3", "classes-4"])
def test_heads_front_without_the_heads_views_leaves_the_softmaxes_to_aten(case):
    """Logits that are not the channels around inc's run of the same map: no probs (None), M0
    still ATen's bits."""
    heads = _heads(torch.float16, seed=4)
    other = _heads(torch.float16, seed=5)
    cls, st = {"other-map": (other[:, 0:5], other[:, 45:47]),
               "shifted": (heads[:, 1:6], heads[:, 45:47]),
               "states-3": (heads[:, 0:5], heads[:, 45:48]),
               "classes-4": (heads[:, 1:5], heads[:, 45:47])}[case]
    inc, _, _, (probs, m0f, m0) = _front(heads, torch.float16, True, cls, st)
    assert probs is None
    assert torch.equal(m0f, torch.cumsum(inc, 1, dtype=torch.float32))
