# SPDX-License-Identifier: Apache-2.0
"""fsd_corner_decode's CUDA kernel launched beside the SGRU rollout that writes its hidden maps
(ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h, the engine's $PRIORMOTION_FSD_PIPELINED=1):
each step's blocks wait on the rollout's step counter. Its outputs must be the op's bits after the
rollout, on every shape, in a CUDA graph, and where it falls back (no fused two-barrier rollout)."""
import pytest
import torch

from priormotion_rt.ops import fsd_corner_decode, fsd_corner_weight

from test_fsd_corner_decode import _case
from test_sgru_step import CL, _from_terms, _fused_inputs, _terms, cuda_only

SHAPES = [(1, 64, 64, 20), (2, 13, 21, 6), (3, 8, 8, 2), (1, 1, 9, 1)]
SHAPE_IDS = ["design", "partial-tiles", "three-images", "one-row"]


def _fsd_args(b, hh, ww, dtype, seed=7):
    """corner weight, base, 1x1 weight and bias of an FSD over (b, 64, hh, ww) hidden maps."""
    _, w3, base, w2, b2 = _case(b, 1, 64, 32, hh, ww, 2, 4, seed=seed)
    return (fsd_corner_weight(w3, 4).to("cuda", dtype).contiguous(memory_format=CL),
            base.to("cuda", dtype).contiguous(memory_format=CL), w2.float().cuda(), b2.float().cuda())


def _pipelined(h0, terms, steps, candidate, fsd):
    import priormotion_rt._C as ext  # the hook lives on the pybind11 module
    return ext._sgru_rollout_then_fsd_pipelined_cuda(h0, *terms, steps, candidate, *fsd, 4)


def _inputs(dtype, shape, candidate="tanh"):
    b, hh, ww, steps = shape
    m, _, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, candidate)
    with torch.no_grad():
        terms = _terms(m, z)
    return h0.contiguous(memory_format=CL), terms, steps, _fsd_args(b, hh, ww, dtype)


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("shape", SHAPES, ids=SHAPE_IDS)
def test_cuda_pipelined_equals_the_op_after_the_rollout(dtype, candidate, shape):
    """The rollout's states are the rollout's alone (the consumer changes none of them) and the
    increments are fsd_corner_decode's of those states, bit for bit; the FSD did wait on the
    fused rollout's counter."""
    h0, terms, steps, fsd = _inputs(dtype, shape, candidate)
    hs, delta, waited = _pipelined(h0, terms, steps, candidate, fsd)
    assert waited
    assert torch.equal(hs, _from_terms(h0, *terms, steps, candidate))
    want = fsd_corner_decode(hs, *fsd, 4, backend="native")
    assert delta.shape == want.shape == (shape[0], steps, 2, 4 * shape[1], 4 * shape[2])
    assert torch.equal(delta, want)


@cuda_only
@pytest.mark.parametrize("phases", ["4", "8", "16", "5"])
@pytest.mark.parametrize("shape", SHAPES[:3], ids=SHAPE_IDS[:3])
def test_cuda_pipelined_phases_a_block(phases, shape, monkeypatch):
    """$PRIORMOTION_FSD_PIPELINED_PHASES (4, 8 or 16 of the 16 phases a block, read at each
    launch; any other value, "5" here, means 16) changes only how the work is cut into blocks:
    the op's bits after the rollout."""
    monkeypatch.setenv("PRIORMOTION_FSD_PIPELINED_PHASES", phases)
    h0, terms, steps, fsd = _inputs(torch.float16, shape)
    hs, delta, waited = _pipelined(h0, terms, steps, "tanh", fsd)
    assert waited
    assert torch.equal(delta, fsd_corner_decode(hs, *fsd, 4, backend="native"))


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16])
def test_cuda_pipelined_in_a_graph(dtype):
    """Captured in a CUDA graph (where the programmatic edge becomes a graph edge), replays with
    new states and z terms equal eager calls, and the counter is cleared each replay."""
    h0, terms, steps, fsd = _inputs(dtype, SHAPES[0])
    gz, cz, wg, wc = terms
    zt = gz._base if gz._base is not None else gz  # the one map both terms slice
    torch.cuda.synchronize()
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        _pipelined(h0, terms, steps, "tanh", fsd)  # warm-up outside the capture
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        hs, delta, waited = _pipelined(h0, terms, steps, "tanh", fsd)
    assert waited
    for seed in (3, 4):
        g = torch.Generator().manual_seed(seed)
        h0.copy_(0.8 * torch.randn(h0.shape, generator=g).to(h0))
        zt.copy_(torch.randn(zt.shape, generator=g).to(zt))
        graph.replay()
        torch.cuda.synchronize()
        ref_hs = _from_terms(h0, *terms, steps, "tanh")
        assert torch.equal(hs, ref_hs)
        assert torch.equal(delta, fsd_corner_decode(ref_hs, *fsd, 4, backend="native"))


@cuda_only
@pytest.mark.parametrize("env", ["PRIORMOTION_SGRU_SYNC=neighbors", "PRIORMOTION_SGRU_FUSED=0"])
def test_cuda_pipelined_falls_back_after_other_rollouts(env, monkeypatch):
    """Where the two-barrier grid-barrier kernel does not run (neighbour flags, the per-step path),
    there is no step counter: the FSD runs after the rollout, with the same bits."""
    monkeypatch.setenv(*env.split("="))
    h0, terms, steps, fsd = _inputs(torch.float16, SHAPES[1])
    hs, delta, waited = _pipelined(h0, terms, steps, "tanh", fsd)
    assert not waited
    assert torch.equal(delta, fsd_corner_decode(hs, *fsd, 4, backend="native"))


@cuda_only
def test_cuda_pipelined_on_two_streams_at_once():
    """Two rollout + FSD pairs on two streams at the same time (each FSD waits on its own
    rollout's counter, and each rollout's cooperative grid may find the other pair's FSD blocks
    on the SMs) give each pair's serial bits."""
    cases = [_inputs(torch.float16, SHAPES[0]), _inputs(torch.bfloat16, SHAPES[1])]
    want = [fsd_corner_decode(_from_terms(h0, *t, s, "tanh"), *f, 4, backend="native")
            for h0, t, s, f in cases]
    torch.cuda.synchronize()
    streams = [torch.cuda.Stream() for _ in cases]
    outs = []
    for st, (h0, t, s, f) in zip(streams, cases):
        st.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(st):
            outs.append(_pipelined(h0, t, s, "tanh", f)[1])
    torch.cuda.synchronize()
    for got, exp in zip(outs, want):
        assert torch.equal(got, exp)
