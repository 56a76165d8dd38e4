# SPDX-License-Identifier: Apache-2.0
"""The PriorMotion engine's TSA passes (engine/tsa_tokens.h) on their own, through the extension's
test hooks: the motion-token embedding (CPU; CUDA with TSA's first LayerNorm in the same pass) and
the mean over time (CPU), against float64, within twice the error of ATen's ops in the same dtype;
the CUDA tokens have the CPU pass's bits; unsupported shapes and bad inputs raise naming the pass.
The frame-level tests (test_engine_priormotion.py) check the engine routes; these cases are small,
so compute-sanitizer's racecheck can run over the CUDA pass (tools/gpu_session.sh santests)."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native

pytestmark = pytest.mark.skipif(not _native.available(), reason="extension not built")

DTYPES = (torch.float32, torch.bfloat16, torch.float16)
# Max abs error against float64 for O(1) outputs; the bar is max(this, 2 x ATen's in the dtype).
TOL = {torch.float32: 2e-6, torch.bfloat16: 2e-2, torch.float16: 2e-3}


def _C():
    import priormotion_rt._C as ext  # the test hooks live on the pybind11 module
    return ext


def _case(n, t, d, seed=0):
    g = torch.Generator().manual_seed(seed)
    seq = torch.randn(n, t, 2, generator=g, dtype=torch.float64) * 2
    weight = torch.randn(d, 2, generator=g, dtype=torch.float64)
    bias = torch.randn(t, d, generator=g, dtype=torch.float64) * 0.5
    return seq, weight, bias


def _tokens_truth(seq, weight, bias):  # (N*T, D) in float64
    return (seq @ weight.t() + bias).reshape(-1, weight.shape[0])


def _tokens_aten(seq, weight, bias, dtype):  # the engine's ATen route: linear + add in dtype
    return (F.linear(seq.to(dtype), weight.to(dtype)) + bias.to(dtype)).reshape(-1, weight.shape[0])


def _bar(out, aten, truth, dtype):
    err = (out.double().cpu() - truth).abs().max().item() if out.numel() else 0.0
    aten_err = (aten.double().cpu() - truth).abs().max().item() if aten.numel() else 0.0
    return err, max(TOL[dtype] * max(1.0, truth.abs().max().item() if truth.numel() else 1.0), 2 * aten_err)


def _cpu_supported(dtype, d):
    return _C()._engine_tsa_tokens_supported(torch.empty(0, dtype=dtype), d)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n,t,d", [(37, 5, 64), (1, 20, 64), (300, 5, 16), (9, 3, 48), (65, 4, 128),
                                   (5, 2, 192), (3, 1, 256), (0, 5, 64)])
@pytest.mark.parametrize("layout", ["contiguous", "strided"])
def test_cpu_motion_tokens_match_float64(dtype, n, t, d, layout):
    if not _cpu_supported(dtype, d):
        pytest.skip("the CPU pass needs AVX-512 or AVX2 (ATen's ops run instead)")
    seq, weight, bias = _case(n, t, d, seed=d + t)
    s = seq.to(dtype)
    if layout == "strided":  # (N, T, 2) read through a wider, time-major buffer
        wide = torch.zeros(t, n, 5, dtype=dtype)
        wide[..., 1:4:2] = s.transpose(0, 1)
        s = wide.transpose(0, 1)[..., 1:4:2]
        assert n == 0 or not s.is_contiguous()
    out = _C()._engine_motion_tokens_cpu(s, weight.to(dtype), bias.to(dtype))
    assert out.shape == (n * t, d) and out.dtype == dtype and out.is_contiguous()
    truth = _tokens_truth(s.double(), weight.to(dtype).double(), bias.to(dtype).double())
    err, bar = _bar(out, _tokens_aten(s, weight, bias, dtype), truth, dtype)
    assert err <= bar, (err, bar)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n,t,d", [(37, 5, 64), (300, 20, 16), (9, 3, 48), (65, 1, 128), (0, 5, 64)])
def test_cpu_time_mean_matches_float64(dtype, n, t, d):
    if not _cpu_supported(dtype, d):
        pytest.skip("the CPU pass needs AVX-512 or AVX2 (ATen's mean runs instead)")
    g = torch.Generator().manual_seed(n + t)
    x = (torch.randn(n, t, d, generator=g, dtype=torch.float64) + 3).to(dtype)
    out = _C()._engine_time_mean_cpu(x)
    assert out.shape == (n, d) and out.dtype == dtype
    truth = x.double().mean(1)
    err, bar = _bar(out, x.mean(1), truth, dtype)
    assert err <= bar, (err, bar)


def test_cpu_passes_propagate_nan():
    """A NaN coordinate gives NaN in that token row only; a NaN token gives NaN in that mean only."""
    if not _cpu_supported(torch.float32, 64):
        pytest.skip("the CPU pass needs AVX-512 or AVX2")
    seq, weight, bias = (a.float() for a in _case(4, 5, 64))
    seq[2, 3, 1] = float("nan")
    out = _C()._engine_motion_tokens_cpu(seq, weight, bias).view(4, 5, 64)
    assert out[2, 3].isnan().all() and out.isnan().sum() == 64
    x = torch.randn(3, 5, 64)
    x[1, 4, 7] = float("inf")
    m = _C()._engine_time_mean_cpu(x)
    assert m[1, 7].isinf() and m.isfinite().sum() == 3 * 64 - 1


def test_cpu_passes_refuse_what_they_do_not_run():
    """Widths the passes have no loop for and malformed inputs raise an error naming the pass (the
    engine checks tsa_tokens_supported first and keeps ATen's ops for them)."""
    if not _cpu_supported(torch.float32, 64):
        pytest.skip("the CPU pass needs AVX-512 or AVX2")
    assert not _cpu_supported(torch.float32, 80) and not _cpu_supported(torch.float64, 64)
    seq, weight, bias = (a.float() for a in _case(4, 5, 64))
    with pytest.raises(RuntimeError, match="motion_tokens_cpu"):
        _C()._engine_motion_tokens_cpu(torch.zeros(4, 5, 3), weight, bias)
    with pytest.raises(RuntimeError, match="motion_tokens_cpu"):
        _C()._engine_motion_tokens_cpu(seq, weight, bias[:4])
    with pytest.raises(RuntimeError, match="motion_tokens_cpu"):
        _C()._engine_motion_tokens_cpu(seq.double(), weight, bias)
    with pytest.raises(RuntimeError, match="time_mean_cpu"):
        _C()._engine_time_mean_cpu(torch.zeros(4, 0, 64))
    with pytest.raises(RuntimeError, match="time_mean_cpu"):
        _C()._engine_time_mean_cpu(torch.zeros(4, 64, 5).transpose(1, 2))
    with pytest.raises(RuntimeError, match="time_mean_cpu"):
        _C()._engine_time_mean_cpu(torch.zeros(4, 5, 80))


def _cuda_args(n, t, seed, dtype, strided=False):
    seq, weight, bias = _case(n, t, 64, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    nw, nb = torch.rand(64, generator=g) + 0.5, torch.randn(64, generator=g)
    s = seq.to(dtype).cuda()
    if strided:
        s = torch.zeros(t, n, 3, dtype=dtype, device="cuda")
        s[..., 1:] = seq.to(dtype).transpose(0, 1).cuda()
        s = s.transpose(0, 1)[..., 1:]
    wt = weight.to(dtype).float().t().contiguous().cuda()
    return s, weight.to(dtype), bias.to(dtype), wt, nw.cuda(), nb.cuda()


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n,t", [(1, 5), (37, 5), (4096, 5), (1023, 20), (3, 1), (0, 5)])
@pytest.mark.parametrize("strided", [False, True])
def test_cuda_tokens_and_layer_norm_match_float64(dtype, n, t, strided):
    """motion_tokens_ln_cuda: the tokens within twice ATen's error of float64 (and the CPU pass's
    bits where it runs), their LayerNorm within twice layer_norm_rows' reference error on the same
    rounded tokens; row counts that leave a warp's last rows past the end."""
    s, w, b, wt, nw, nb = _cuda_args(n, t, seed=n + t, dtype=dtype, strided=strided)
    x, ln = _C()._engine_motion_tokens_ln_cuda(s, wt, b.float().cuda(), nw, nb, 1e-5)
    assert x.shape == ln.shape == (n * t, 64) and x.dtype == ln.dtype == dtype
    truth = _tokens_truth(s.double().cpu(), w.double(), b.double())
    err, bar = _bar(x, _tokens_aten(s.cpu(), w, b, dtype), truth, dtype)
    assert err <= bar, (err, bar)
    if _cpu_supported(dtype, 64):
        assert torch.equal(x.cpu(), _C()._engine_motion_tokens_cpu(s.cpu(), w, b))
    if n == 0:
        return
    ln_truth = F.layer_norm(x.double().cpu(), (64,), nw.double().cpu(), nb.double().cpu(), 1e-5)
    ln_ref = F.layer_norm(x.float(), (64,), nw, nb, 1e-5).to(dtype)
    err, bar = _bar(ln, ln_ref, ln_truth, dtype)
    assert err <= bar, (err, bar)


@pytest.mark.cuda
def test_cuda_pass_repeats_and_refuses_bad_inputs():
    """The same inputs give the same bits twice (and inside a CUDA graph); wrong widths, parameter
    dtypes and devices raise naming motion_tokens_ln_cuda."""
    s, w, b, wt, nw, nb = _cuda_args(513, 5, seed=3, dtype=torch.float16)
    bf = b.float().cuda()
    x1, ln1 = _C()._engine_motion_tokens_ln_cuda(s, wt, bf, nw, nb, 1e-5)
    x2, ln2 = _C()._engine_motion_tokens_ln_cuda(s, wt, bf, nw, nb, 1e-5)
    assert torch.equal(x1, x2) and torch.equal(ln1, ln2)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        x3, ln3 = _C()._engine_motion_tokens_ln_cuda(s, wt, bf, nw, nb, 1e-5)
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(x1, x3) and torch.equal(ln1, ln3)
    for bad in [(s[..., :1], wt, bf, nw, nb), (s, wt.half(), bf, nw, nb), (s, wt, bf[:4], nw, nb),
                (s, wt, bf, nw.cpu(), nb), (s.cpu(), wt, bf, nw, nb),
                (torch.zeros(5, 5, 2, device="cuda", dtype=torch.float64), wt, bf, nw, nb)]:
        with pytest.raises(RuntimeError, match="motion_tokens_ln_cuda"):
            _C()._engine_motion_tokens_ln_cuda(*bad, 1e-5)


def _m0(b, t, h, w, dtype, cells_last, seed):
    """A motion map M0 (B, T, 2, H, W) in dtype with values spread over many binades (the pooled
    sums then round differently in other orders); cells-last as the CUDA engine writes it."""
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(b, t, 2, h, w, generator=g) * torch.exp2(torch.randint(-12, 6, (b, t, 2, h, w), generator=g))
    m = m.to(dtype)
    if cells_last:
        m = m.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)
    return m.cuda()


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,t,h,w,down", [(1, 20, 64, 64, 4), (2, 5, 16, 48, 4), (1, 3, 8, 8, 2),
                                          (3, 1, 4, 4, 4), (1, 4, 6, 9, 3), (0, 5, 8, 8, 4)])
@pytest.mark.parametrize("cells_last", [True, False])
def test_cuda_pooled_tokens_equal_the_pass_over_atens_pool(dtype, b, t, h, w, down, cells_last):
    """motion_tokens_ln_pooled_cuda pools M0 itself: its outputs equal motion_tokens_ln_cuda's
    over ATen's avg_pool2d of the same M0 (the engine's other route) bit for bit, for M0
    cells-last (the CUDA engine's) and contiguous, odd windows and grids included."""
    m0 = _m0(b, t, h, w, dtype, cells_last, seed=b + t + h + down)
    _, weight, bias = _case(1, t, 64, seed=t)
    g = torch.Generator().manual_seed(7)
    nw, nb = (torch.rand(64, generator=g) + 0.5).cuda(), torch.randn(64, generator=g).cuda()
    wt = weight.to(dtype).float().t().contiguous().cuda()
    bf = bias.to(dtype).float().cuda()
    x, ln = _C()._engine_motion_tokens_ln_pooled_cuda(m0, down, wt, bf, nw, nb, 1e-5)
    n = b * (h // down) * (w // down)
    assert x.shape == ln.shape == (n * t, 64) and x.dtype == ln.dtype == dtype
    if n == 0:
        return
    pooled = F.avg_pool2d(m0.reshape(b, 2 * t, h, w), down)
    seq = pooled.permute(0, 2, 3, 1).reshape(n, t, 2)
    x_ref, ln_ref = _C()._engine_motion_tokens_ln_cuda(seq, wt, bf, nw, nb, 1e-5)
    assert torch.equal(x, x_ref) and torch.equal(ln, ln_ref)


@pytest.mark.cuda
def test_cuda_pooled_pass_refuses_bad_inputs():
    """Wrong ranks, a window that does not divide the grid, parameters of the wrong shape or
    device raise naming motion_tokens_ln_pooled_cuda."""
    m0 = _m0(1, 5, 8, 8, torch.float16, True, seed=1)
    _, weight, bias = _case(1, 5, 64, seed=5)
    wt, bf = weight.float().t().contiguous().cuda(), bias.float().cuda()
    nw, nb = torch.ones(64, device="cuda"), torch.zeros(64, device="cuda")
    for bad in [(m0[:, :, :1], 4, wt, bf, nw, nb), (m0, 3, wt, bf, nw, nb), (m0, 0, wt, bf, nw, nb),
                (m0, 4, wt, bf[:2], nw, nb), (m0, 4, wt, bf, nw.cpu(), nb), (m0.cpu(), 4, wt, bf, nw, nb),
                (m0.double(), 4, wt, bf, nw, nb), (m0[0], 4, wt, bf, nw, nb)]:
        with pytest.raises(RuntimeError, match="motion_tokens_ln_pooled_cuda"):
            _C()._engine_motion_tokens_ln_pooled_cuda(*bad, 1e-5)
