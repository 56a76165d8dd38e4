# SPDX-License-Identifier: Apache-2.0
"""The CUDA engine's instance inputs (engine/instance_inputs_cuda.cu) on their own, through the
test hook _C._engine_instance_inputs_cuda, against the ATen route of RVpE::instances written out
here op for op: the cells' positions bit for bit (the same float32 operations in the same order),
the means (class probabilities, displacement) within float32 round-off of ATen's and at least as
close to float64 (for the 2 x 2 cells ATen's bits: they sum in its reduction's order), for
the design's 2 x 2 cells and other blocks, strided probabilities and instances at the grid's
edges."""
import pytest
import torch

from priormotion_rt import _native

CUDA = torch.cuda.is_available() and _native.available() and hasattr(
    _native._C, "_engine_instance_inputs_cuda")
pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not CUDA, reason="needs a GPU and a CUDA build of the extension")]
DOWN = 4


def _aten_route(m0f, probs, index, blk, cell, scale):
    """RVpE::instances (csrc/engine/priormotion_rvpe.cpp) after the top-k, op for op (in m0f's
    dtype: float32 as the engine, float64 for the reference)."""
    b, tf, _, hh, ww = m0f.shape
    n_ins, ncls, w = index.shape[1], probs.shape[1], ww // DOWN
    off, nc = (DOWN - blk) // 2, blk * blk
    d = torch.arange(blk, device=index.device)
    rows = ((torch.div(index, w, rounding_mode="floor") * DOWN + off).view(b, n_ins, 1, 1)
            + d.view(1, 1, blk, 1)).expand(b, n_ins, blk, blk).reshape(b, n_ins, nc)
    cols = ((torch.remainder(index, w) * DOWN + off).view(b, n_ins, 1, 1)
            + d.view(1, 1, 1, blk)).expand(b, n_ins, blk, blk).reshape(b, n_ins, nc)
    lin = (rows * ww + cols).reshape(b, 1, n_ins * nc)
    disp = (m0f.reshape(b, tf * 2, hh * ww).gather(2, lin.expand(b, tf * 2, n_ins * nc))
            .view(b, tf, 2, n_ins, nc).permute(0, 3, 1, 4, 2))
    cp = (probs.reshape(b, ncls, hh * ww).gather(2, lin.expand(b, ncls, n_ins * nc))
          .view(b, ncls, n_ins, nc).mean(-1).transpose(1, 2))
    centre = torch.stack([(rows.to(m0f.dtype) + 0.5 - hh / 2.0) * cell,
                          (cols.to(m0f.dtype) + 0.5 - ww / 2.0) * cell], -1) / scale
    moved = centre.unsqueeze(2) + disp / scale
    return torch.cat([moved.flatten(3), cp.unsqueeze(2).expand(b, n_ins, tf, ncls), disp.mean(3)],
                     -1).reshape(b * n_ins, tf, 2 * nc + ncls + 2)


def _inputs(b=2, tf=20, hh=64, ww=96, n_ins=64, seed=0, strided_probs=True):
    g = torch.Generator().manual_seed(seed)
    m0f = (torch.randn(b, tf, 2, hh, ww, generator=g) * 3).cumsum(1).cuda()
    logits = torch.randn(b, 7, hh, ww, generator=g).cuda()
    probs = torch.softmax(logits, 1)
    probs = probs[:, :5] if strided_probs else probs[:, :5].contiguous()  # the engine's cs slice
    cells = (hh // DOWN) * (ww // DOWN)
    index = torch.stack([torch.randperm(cells, generator=g)[:n_ins] for _ in range(b)]).cuda()
    index[0, :4] = torch.tensor([0, ww // DOWN - 1, cells - ww // DOWN, cells - 1])  # the corners
    return m0f, probs, index


def _check(m0f, probs, index, blk, cell, scale):
    got = _native._C._engine_instance_inputs_cuda(m0f, probs, index, DOWN, blk, cell, scale)
    exp = _aten_route(m0f, probs, index, blk, cell, scale)
    ref = _aten_route(m0f.double(), probs.double(), index, blk, cell, scale)
    assert got.shape == exp.shape and got.dtype == torch.float32
    pos = 2 * blk * blk  # the positions: no reduction, ATen's bits
    assert torch.equal(got[..., :pos], exp[..., :pos]), (got - exp)[..., :pos].abs().max().item()
    # The means: float32 round-off of ATen's, and as close to float64 as ATen's sums are (twice
    # their worst error plus an ulp of the largest mean: with 1 x 1 cells both are exact).
    mg, me, mr = got[..., pos:], exp[..., pos:], ref[..., pos:]
    torch.testing.assert_close(mg, me, rtol=1e-6, atol=1e-6)
    err, err_aten = ((m.double() - mr).abs().max().item() for m in (mg, me))
    assert err <= 2 * err_aten + torch.finfo(torch.float32).eps * mr.abs().max().item(), (err, err_aten)
    if blk <= 2:  # the design's cells: ATen's summation order, so ATen's bits
        assert torch.equal(got, exp), (got - exp).abs().max().item()


@pytest.mark.parametrize("blk", [1, 2, 3, 4])
@pytest.mark.parametrize("strided_probs", [True, False])
def test_matches_the_aten_route(blk, strided_probs):
    """The design's 2 x 2 cells, 1 x 1 (then every column is ATen's bits) and larger blocks."""
    m0f, probs, index = _inputs(strided_probs=strided_probs)
    _check(m0f, probs, index, blk, 0.25, 32.0)


def test_padded_and_odd_sizes():
    """Instances padded with cell 0 (tiny grids), one step, batch 1, a scale that is not a power
    of two (the reciprocal is rounded)."""
    m0f, probs, index = _inputs(b=1, tf=1, hh=16, ww=32, n_ins=30, seed=3)
    index = torch.cat([index, torch.zeros_like(index[:, :10])], 1)  # as RVpE pads to Nins
    _check(m0f, probs, index, 2, 0.2, 30.0)


def test_bad_inputs():
    m0f, probs, index = _inputs(b=1, tf=2, hh=16, ww=16, n_ins=4)
    call = _native._C._engine_instance_inputs_cuda
    with pytest.raises(RuntimeError, match="m0f must be"):
        call(m0f.double(), probs, index, DOWN, 2, 0.25, 32.0)
    with pytest.raises(RuntimeError, match="probs must be"):
        call(m0f, probs[:, :, :8], index, DOWN, 2, 0.25, 32.0)
    with pytest.raises(RuntimeError, match="index must be"):
        call(m0f, probs, index.int(), DOWN, 2, 0.25, 32.0)
    with pytest.raises(RuntimeError, match="out of range"):
        call(m0f, probs, index, DOWN, 5, 0.25, 32.0)
    assert call(m0f, probs, index[:, :0], DOWN, 2, 0.25, 32.0).shape == (0, 2, 15)
