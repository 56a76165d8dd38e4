# SPDX-License-Identifier: Apache-2.0
"""lstm_final_state against float64 (its reference and nn.LSTM: within twice the float32
reference's own error), the fused CUDA kernel's shapes and the composite fallback's, rows that are
not a multiple of a block, T = 0, N = 0, non-contiguous inputs, NaN staying in its row, opcheck and
bad input."""
import pytest
import torch

from priormotion_rt import _native
from priormotion_rt.ops import lstm_final_state, lstm_final_state_reference

from conftest import DEVICES

pytestmark = pytest.mark.skipif(not _native.available()
                                or not hasattr(torch.ops.priormotion, "lstm_final_state"),
                                reason="extension without lstm_final_state")

TOL = 1e-5  # max abs error against float64 (h and c are O(1)); the bar is max(this, 2 x float32 ref)


def _case(n, t, i, h, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = h ** -0.5  # nn.LSTM's init range
    x = torch.randn(n, t, i, generator=g, dtype=torch.float64)
    w = [(torch.rand(*s, generator=g, dtype=torch.float64) * 2 - 1) * k * 2
         for s in [(4 * h, i), (4 * h, h), (4 * h,), (4 * h,)]]
    return x, *w


def _check(device, args):
    truth = lstm_final_state_reference(*args)
    f32 = [a.float() for a in args]
    ref = lstm_final_state_reference(*f32)
    out = lstm_final_state(*[a.to(device) for a in f32], backend="native")
    for o, r, tr, name in zip(out, ref, truth, "hc"):
        assert o.shape == tr.shape and o.dtype == torch.float32 and o.is_contiguous(), name
        err = (o.double().cpu() - tr).abs().max().item()
        ref_err = (r.double() - tr).abs().max().item()
        assert err <= max(TOL, 2 * ref_err), (name, err, ref_err)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("n, t, i, h", [
    (64, 20, 15, 64),   # PriorMotion's instances at batch 1 (the fused kernel)
    (512, 20, 15, 64),  # batch 8
    (9, 3, 7, 32),      # rows not a multiple of the kernel's 4-row block
    (5, 1, 1, 16),
    (6, 4, 3, 8),       # H outside the instantiations: the composite path
    (4, 2, 100, 64),    # W_ih^T over 48 KB of shared memory: the composite path
])
def test_matches_float64(device, n, t, i, h, monkeypatch):
    _check(device, _case(n, t, i, h))
    if device == "cuda":  # the opt-in one-row form (input products first) on the same shapes
        monkeypatch.setenv("PRIORMOTION_LSTM_PRE", "1")
        _check(device, _case(n, t, i, h))


@pytest.mark.cuda
@pytest.mark.parametrize("n, t", [(64, 20), (1024, 20), (64, 64)])
def test_cuda_tuned_route_changes_no_bit(n, t, monkeypatch):
    """The tuned route (the default since session 32): x prefetched a step ahead, and one row a
    block for few rows (PriorMotion's 64 instances at batch 1: 64 blocks instead of 16; 1,024 rows
    keep four a block on any GPU of <= 512 SMs); with one row a block the input products of all
    steps first with PRIORMOTION_LSTM_PRE=1, where they fit in 48 KB of shared memory (T = 20;
    T = 64 does not: the per-step form). The same operations in the same order, so the same bits
    as session 19's fixed four-row kernel (PRIORMOTION_LSTM_ROWS=4); and within the float64
    bound."""
    args = _case(n, t, 15, 64, seed=5)
    x, *w = (a.float().cuda() for a in args)
    monkeypatch.setenv("PRIORMOTION_LSTM_ROWS", "4")
    fixed = lstm_final_state(x, *w, backend="native")
    monkeypatch.delenv("PRIORMOTION_LSTM_ROWS")
    tuned = lstm_final_state(x, *w, backend="native")
    monkeypatch.setenv("PRIORMOTION_LSTM_PRE", "1")
    pre = lstm_final_state(x, *w, backend="native")
    assert all(torch.equal(a, b) for a, b in zip(fixed, tuned))
    assert all(torch.equal(a, b) for a, b in zip(fixed, pre))
    _check("cuda", args)


def test_reference_is_nn_lstm():
    x, w_ih, w_hh, b_ih, b_hh = _case(7, 6, 5, 16, seed=1)
    lstm = torch.nn.LSTM(5, 16, batch_first=True).double()
    with torch.no_grad():
        for p, v in zip([lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0],
                        [w_ih, w_hh, b_ih, b_hh]):
            p.copy_(v)
        _, (hn, cn) = lstm(x)
    h, c = lstm_final_state_reference(x, w_ih, w_hh, b_ih, b_hh)
    assert torch.allclose(h, hn[0], atol=1e-12) and torch.allclose(c, cn[0], atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_steps_and_rows(device):
    x, *w = (a.float().to(device) for a in _case(3, 4, 5, 16))
    h, c = lstm_final_state(x[:, :0], *w, backend="native")
    assert h.shape == (3, 16) and not h.any() and not c.any()
    h, c = lstm_final_state(x[:0], *w, backend="native")
    assert h.shape == (0, 16) and c.shape == (0, 16)


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous_and_nan_rows(device):
    x, *w = (a.float().to(device) for a in _case(8, 5, 6, 64, seed=2))
    xt = x.transpose(0, 1).contiguous().transpose(0, 1)  # same values, non-contiguous
    w_hh_t = w[1].t().contiguous().t()
    a = lstm_final_state(x, *w, backend="native")
    b = lstm_final_state(xt, w[0], w_hh_t, w[2], w[3], backend="native")
    assert all(torch.equal(p, q) for p, q in zip(a, b))
    x[3, 2, 1] = float("nan")
    h, c = lstm_final_state(x, *w, backend="native")
    assert h[3].isnan().all() and not h[torch.arange(8, device=device) != 3].isnan().any()
    assert torch.equal(h[:3], a[0][:3]) and torch.equal(c[4:], a[1][4:])


def test_opcheck():
    args = [a.float() for a in _case(5, 3, 4, 16, seed=3)]
    torch.library.opcheck(torch.ops.priormotion.lstm_final_state.default, tuple(args))


def _f(*shapes, dtype=torch.float32):
    return [torch.zeros(*s, dtype=dtype) for s in shapes]


@pytest.mark.parametrize("args, match", [
    (_f((2, 3), (8, 3), (8, 2), (8,), (8,)), r"x must be \(N, T, I\)"),
    (_f((2, 3, 4), (8, 4), (8, 3), (8,), (8,)), r"w_hh must be \(4H, H\)"),
    (_f((2, 3, 4), (8, 5), (8, 2), (8,), (8,)), r"w_ih must be \(4H, I\) = \(8, 4\)"),
    (_f((2, 3, 4), (8, 4), (8, 2), (7,), (8,)), r"b_ih must be \(4H,\) = \(8,\)"),
    (_f((2, 3, 4), (8, 4), (8, 2), (8,), (8, 1)), r"b_hh must be \(4H,\)"),
    (_f((2, 3, 4), (8, 4), (8, 2), (8,), (8,), dtype=torch.float64), "x must be float32"),
    (_f((2, 3, 4)) + _f((8, 4), dtype=torch.float16) + _f((8, 2), (8,), (8,)), "w_ih must be float32"),
])
def test_bad_inputs(args, match):
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.lstm_final_state(*args)
