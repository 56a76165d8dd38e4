# SPDX-License-Identifier: Apache-2.0
"""stable_topk (the k largest of each row, descending, ties by the lower index): the op on the CPU
and on CUDA against its reference bit for bit (values by their bits: signed zeros and NaNs too) over
random rows, exact ties, PriorMotion's -1 keys with a few peaks, NaN / +-inf and signed zeros, at
the kernel's shapes, its limit (16,384) and past it (the composite); a CUDA graph, the schema,
opcheck, strided x and bad input. The reference's own tests run without the op."""
import pytest
import torch

from priormotion_rt import _native
from priormotion_rt.ops import stable_topk, stable_topk_reference

from conftest import DEVICES, capture_cuda_graph

needs_op = pytest.mark.skipif(not _native.available()
                              or not hasattr(torch.ops.priormotion, "stable_topk"),
                              reason="extension without stable_topk (priormotion::stable_topk is "
                                     "not registered: rebuild it with csrc/ops/stable_topk)")

SCHEMA = "priormotion::stable_topk(Tensor x, int k) -> (Tensor values, Tensor indices)"
NAN = float("nan")
INF = float("inf")
KINDS = ("random", "ties", "peaks", "nonfinite", "zeros")
SHAPES = [
    (1, 4096, 64), (2, 4096, 64),  # PriorMotion's instance selection at batch 1 / 2
    (3, 17, 17),                   # a short row, k = N
    (1, 1, 1),
    (4, 1000, 0),                  # k = 0: empty (B, 0)
    (0, 10, 3),                    # B = 0: empty (0, k)
    (2, 16384, 64),                # the kernel's longest row
    (1, 20000, 64),                # past it: the composite on CUDA
    (5, 3000, 3000),               # k = N: the whole sorted row
]


def _rows(kind, b, n, k, seed=0):
    """(B, N) float32 on the CPU. random: normal; ties: {1.0, 0.5, 0.0, -1.0} (1.0 and 0.5 rare,
    so the top k crosses value groups); peaks: PriorMotion's keys, -1 everywhere but a few peaks
    (k/2, none, 2k, one a row in turn; peak scores in 1/16 steps: ties among peaks too);
    nonfinite: NaN of either sign, +-inf and numbers (a row in turn with 25% NaN, with ~k/2
    non-NaN cells only, and half -inf then half NaN); zeros: +0.0 / -0.0 mixed with a few -1 and
    ~k/4 positives."""
    g = torch.Generator().manual_seed(seed)
    if kind == "random":
        return torch.randn(b, n, generator=g)
    u = torch.rand(b, n, generator=g)
    if kind == "ties":
        a = min(max(k / (3 * n), 0.001), 0.2)
        return torch.where(u < a, 1.0, torch.where(u < 2 * a, 0.5,
                                                   torch.where(u < 0.6, 0.0, -1.0)))
    x = torch.empty(b, n)
    if kind == "peaks":
        x.fill_(-1.0)
        for r in range(b):
            m = min(n, (k // 2, 0, 2 * k, 1)[r % 4])
            pos = torch.randperm(n, generator=g)[:m]
            x[r, pos] = torch.randint(0, 17, (m,), generator=g).float() / 16
        return x
    if kind == "nonfinite":
        nans = torch.where(torch.rand(b, n, generator=g) < 0.5, NAN, -NAN)  # both sign bits
        for r in range(b):
            pattern = (r + 1) % 3  # a single row gets the NaNs-in-the-top-k pattern
            if pattern == 0:
                row = torch.randn(n, generator=g)
                row = torch.where(u[r] < 0.05, INF, torch.where(u[r] < 0.10, -INF, row))
                x[r] = torch.where(u[r] > 0.75, nans[r], row)
            elif pattern == 1:
                x[r] = nans[r]
                m = min(n, max(1, k // 2))
                pos = torch.randperm(n, generator=g)[:m]
                vals = torch.randn(m, generator=g)
                vals[::3], vals[1::3] = INF, -INF
                x[r, pos] = vals
            else:
                x[r] = -INF
                x[r, : n // 2] = nans[r, : n // 2]
        return x
    assert kind == "zeros", kind
    x = torch.where(u < 0.5, 0.0, -0.0)
    x = torch.where(torch.rand(b, n, generator=g) < 0.05, -1.0, x)
    for r in range(b):
        m = min(n, max(1, k // 4))
        pos = torch.randperm(n, generator=g)[:m]
        x[r, pos] = torch.rand(m, generator=g) + 0.5
    return x


def _assert_same(got, want):
    """Both outputs equal, the values by their bits (so signed zeros and NaNs count)."""
    (gv, gi), (wv, wi) = got, want
    assert gi.dtype == torch.int64 and gv.dtype == wv.dtype
    assert gv.shape == wv.shape and gi.shape == wi.shape
    assert torch.equal(gi.cpu(), wi.cpu())
    assert torch.equal(gv.cpu().view(torch.int32), wv.cpu().view(torch.int32))


# ------------------------------------------------------------------------------------------------
# The reference (no native op needed)

def test_reference_by_hand():
    """Descending, equal values (signed zeros too) by index, -inf then the NaNs (either sign) last;
    the values keep x's bits."""
    x = torch.tensor([[3.0, 1.0, 3.0, NAN, -INF, -0.0, 0.0, 2.0, -NAN, INF]])
    values, indices = stable_topk_reference(x, 10)
    assert indices.tolist() == [[9, 0, 2, 7, 1, 5, 6, 4, 3, 8]]
    assert torch.equal(values.view(torch.int32), x[:, indices[0]].view(torch.int32))
    assert torch.signbit(values[0, 5]) and not torch.signbit(values[0, 6])  # -0.0 first: index 5
    v3, i3 = stable_topk_reference(x, 3)
    assert i3.tolist() == [[9, 0, 2]] and v3.tolist() == [[INF, 3.0, 3.0]]
    assert i3.is_contiguous() and v3.is_contiguous()


def test_reference_is_topk_on_distinct_values():
    """On distinct values (no ties) the reference is torch.topk (largest, sorted)."""
    x = torch.randn(6, 500, generator=torch.Generator().manual_seed(1))
    values, indices = stable_topk_reference(x, 40)
    want = torch.topk(x, 40, dim=1)
    assert torch.equal(values, want.values) and torch.equal(indices, want.indices)
    assert values.dtype == torch.float32 and indices.dtype == torch.int64


def test_reference_is_select_instances_order():
    """PriorMotion's instance selection (models/rvpe.py): its first k indices of the stable sort of
    -key are the reference's."""
    x = _rows("peaks", 4, 4096, 64, seed=2)
    want = torch.sort(-x, dim=1, stable=True).indices[:, :64]
    assert torch.equal(stable_topk_reference(x, 64)[1], want)


def test_wrapper_backends():
    x = _rows("ties", 3, 50, 7, seed=3)
    _assert_same(stable_topk(x, 7, backend="reference"), stable_topk_reference(x, 7))
    wide = x.double()  # float64: no kernel dtype, "auto" takes the reference
    got = stable_topk(wide, 7)
    assert got[0].dtype == torch.float64 and torch.equal(got[1], stable_topk_reference(x, 7)[1])
    with pytest.raises(ValueError, match="backend must be"):
        stable_topk(x, 7, backend="fast")


# ------------------------------------------------------------------------------------------------
# The op

@needs_op
def test_registered_with_the_schema():
    assert str(torch.ops.priormotion.stable_topk.default._schema) == SCHEMA
    assert _native.has_kernel("stable_topk", "cpu")


@needs_op
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("b, n, k", SHAPES, ids=[f"{b}x{n}k{k}" for b, n, k in SHAPES])
@pytest.mark.parametrize("kind", KINDS)
def test_equals_the_reference(device, kind, b, n, k):
    x = _rows(kind, b, n, k, seed=b + n + k).to(device)
    values, indices = stable_topk(x, k, backend="native")
    assert values.shape == indices.shape == (b, k)
    assert values.dtype == torch.float32 and indices.dtype == torch.int64
    assert values.device.type == indices.device.type == device
    assert values.is_contiguous() and indices.is_contiguous()
    _assert_same((values, indices), stable_topk_reference(x, k))


@needs_op
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("layout", ["transposed", "column_slice"])
def test_strided_x(device, layout):
    """x a view whose rows are not contiguous: the same result as of its contiguous copy."""
    base = _rows("ties", 40, 3000, 64, seed=4).to(device)
    x = base.t().contiguous().t() if layout == "transposed" else base[:, ::2]
    assert not x.is_contiguous()
    _assert_same(stable_topk(x, 64, backend="native"), stable_topk_reference(x.contiguous(), 64))


@needs_op
@pytest.mark.cuda
@pytest.mark.parametrize("b, n, k", [(2, 4096, 64), (1, 20000, 64)])
def test_cuda_graph_replay_equals_eager(b, n, k):
    """Captured once, replayed on new inputs: the eager call's bits (kernel and composite)."""
    x = _rows("peaks", b, n, k, seed=5).cuda()
    run = lambda: stable_topk(x, k, backend="native")  # noqa: E731
    g, out = capture_cuda_graph(run)
    for seed, kind in ((6, "peaks"), (7, "nonfinite"), (8, "ties")):
        x.copy_(_rows(kind, b, n, k, seed=seed))
        g.replay()
        torch.cuda.synchronize()
        _assert_same(out, run())
        _assert_same(out, stable_topk_reference(x, k))


@needs_op
@pytest.mark.parametrize("device", DEVICES)
def test_opcheck(device):
    x = _rows("ties", 3, 17, 5, seed=9).to(device)
    torch.library.opcheck(torch.ops.priormotion.stable_topk.default, (x, 5))


@needs_op
@pytest.mark.parametrize("x, k, match", [
    (torch.zeros(10), 3, "x must"),                         # 1-D
    (torch.zeros(2, 3, 10), 3, "x must"),                   # 3-D
    (torch.zeros(2, 10, dtype=torch.float64), 3, "x must"),
    (torch.zeros(2, 10, dtype=torch.int32), 3, "x must"),
    (torch.zeros(2, 10), -1, "k must"),
    (torch.zeros(2, 10), 11, "k must"),
    (torch.zeros(2, 0), 0, "x must"),                       # N = 0
], ids=["x_1d", "x_3d", "x_float64", "x_int32", "k_negative", "k_above_n", "n0"])
def test_bad_inputs(x, k, match):
    with pytest.raises(RuntimeError, match=match):
        stable_topk(x, k, backend="native")
