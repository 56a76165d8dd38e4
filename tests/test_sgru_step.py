# SPDX-License-Identifier: Apache-2.0
"""sgru_step / sgru_rollout: native kernels vs the float64 reference, dspg.SGRU, layouts, the
sigmoid/tanh accuracy, weight-cache invalidation, opcheck, torch.compile and bad input."""
import os
import subprocess
import sys
import textwrap

import pytest
import torch
import torch.nn.functional as F

from conftest import CPU_AVX2, DEVICES, ISA_CAPABILITIES, REPO, cpu_flags, run_under_capability
from priormotion_rt.models.dspg import SGRU
from priormotion_rt.ops.sgru_step import (sgru_forward, sgru_rollout, sgru_rollout_reference,
                                          sgru_step, sgru_step_reference)

# float32: absolute tolerance against float64 (values are O(1)). Low precision: the kernel's error
# against float64 is at most 2x that of the plain PyTorch step run in the same dtype, plus `floor`
# (a quarter of the dtype's ulp at 1.0) so that tiny cases where the reference happens to be exact
# do not demand exactness.
TOL = {
    torch.float32: {"step_atol": 2e-5, "rollout_atol": 1e-4},
    torch.bfloat16: {"ratio": 2.0, "floor": 2.0 ** -10},
    torch.float16: {"ratio": 2.0, "floor": 2.0 ** -13},
}
DTYPES = list(TOL)
CL = torch.channels_last
HAS_CUDA_KERNEL = torch._C._dispatch_has_kernel_for_dispatch_key("priormotion::sgru_step", "CUDA")


def cuda_only(test):
    """Marks a test as needing a GPU (skipped without one) and this build's CUDA kernel."""
    test = pytest.mark.skipif(not HAS_CUDA_KERNEL,
                              reason="no CUDA kernel of sgru_step in this build")(test)
    return pytest.mark.cuda(test)


@pytest.fixture(autouse=True)
def _float32_references_without_tf32():
    """On CUDA the float32 references (F.conv2d) must be float32: cuDNN's default TF32 is ~1e-3
    off, 50x the tolerance. The kernel itself never uses TF32."""
    old = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32 = old


def make(b=2, hid=16, h=5, w=7, dtype=torch.float32, device="cpu", seed=0):
    """h (B, hid, H, W), gate_z (B, 2*hid, H, W), cand_z (B, hid, H, W), weights of O(1) outputs."""
    g = torch.Generator().manual_seed(seed)
    scale = (9 * hid) ** -0.5
    t = [0.8 * torch.randn(b, hid, h, w, generator=g), torch.randn(b, 2 * hid, h, w, generator=g),
         torch.randn(b, hid, h, w, generator=g),
         2 * scale * torch.randn(2 * hid, hid, 3, 3, generator=g),
         2 * scale * torch.randn(hid, hid, 3, 3, generator=g)]
    return [x.to(dtype).to(device) for x in t]


def ref64(args, candidate):
    return sgru_step_reference(*[a.double() for a in args], candidate)


def assert_close_to_fp64(out, args, candidate, kind="step"):
    dtype = args[0].dtype
    exact = ref64(args, candidate) if kind == "step" else None
    err = (out.double() - exact).abs().max().item() if out.numel() else 0.0
    if dtype == torch.float32:
        assert err <= TOL[dtype]["step_atol"], err
    else:
        ref_err = (sgru_step_reference(*args, candidate).double() - exact).abs().max().item()
        bound = TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"]
        assert err <= bound, (err, ref_err)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("hid", [16, 64])
@pytest.mark.parametrize("batch", [0, 1, 2])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
def test_step_matches_float64(device, dtype, hid, batch, candidate):
    args = make(batch, hid, 5, 7, dtype, device)
    out = sgru_step(*args, candidate, backend="native")
    assert out.shape == (batch, hid, 5, 7) and out.dtype == dtype and out.device == args[0].device
    if batch:
        assert_close_to_fp64(out, args, candidate)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("hw", [(1, 1), (2, 33), (16, 16)])
def test_step_odd_sizes(device, hw):
    args = make(1, 24, *hw, device=device)  # hid = 24: a 16-lane vector plus an 8-lane tail
    assert_close_to_fp64(sgru_step(*args, backend="native"), args, "tanh")


def _misaligned_channels_last(t: torch.Tensor) -> torch.Tensor:
    """t's values in a dense channels-last tensor whose data starts one element past an aligned
    address: .contiguous(channels_last) keeps it, so a kernel sees the odd pointer itself."""
    b, c, hh, ww = t.shape
    flat = torch.empty(t.numel() + 1, dtype=t.dtype, device=t.device)[1:]
    out = flat.as_strided(t.shape, (hh * ww * c, 1, ww * c, c))
    out.copy_(t)
    assert out.is_contiguous(memory_format=CL) and out.data_ptr() % 16 != 0
    return out


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_scalar_paths_odd_hid_and_misaligned_data(device, dtype):
    """hid = 5 (no whole 128-bit vector per pixel) and 2-byte/4-byte misaligned activations: the
    CUDA passes fall back to one element per thread; results must meet the same tolerances."""
    args = make(2, 5, 4, 6, dtype, device)
    assert_close_to_fp64(sgru_step(*args, backend="native"), args, "tanh")
    args = make(2, 16, 4, 6, dtype, device)
    odd = [_misaligned_channels_last(a) for a in args[:3]] + args[3:]
    out = sgru_step(*odd, "relu", backend="native")
    assert_close_to_fp64(out, args, "relu")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_layouts_and_non_contiguous_inputs(device, dtype):
    h, gz, cz, wg, wc = make(2, 16, 6, 9, dtype, device)
    base = sgru_step(h.contiguous(memory_format=CL), gz.contiguous(memory_format=CL),
                     cz.contiguous(memory_format=CL), wg, wc, backend="native")
    assert base.is_contiguous(memory_format=CL)
    out = sgru_step(h, gz, cz, wg, wc, backend="native")
    assert out.is_contiguous() and torch.equal(out, base)
    # Channel slices of wider maps, a spatial transpose round trip, transposed weight storage.
    h_nc = torch.cat([h, h], 1)[:, 16:]
    gz_nc = gz.transpose(2, 3).contiguous().transpose(2, 3)
    cz_nc = torch.cat([cz, cz], 3)[..., :9]
    wg_nc = wg.permute(1, 0, 2, 3).contiguous().permute(1, 0, 2, 3)
    wc_nc = wc.transpose(2, 3).contiguous().transpose(2, 3)
    out = sgru_step(h_nc, gz_nc, cz_nc, wg_nc, wc_nc, backend="native")
    assert torch.equal(out, base)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
def test_nan_propagates_like_the_reference(device, candidate):
    args = make(1, 16, 5, 7, device=device)
    args[1][0, 3, 2, 2] = float("nan")  # u of channel 3 at one cell
    args[2][0, 5, 4, 6] = float("nan")  # candidate of channel 5 at another
    out = sgru_step(*args, candidate, backend="native")
    ref = sgru_step_reference(*args, candidate)
    assert torch.equal(out.isnan(), ref.isnan()) and out.isnan().sum() == 2


def _kernel_sigmoid_tanh(x: torch.Tensor, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel's sigmoid(x) and tanh(x) (x 1-D, any native dtype), read off sgru_step: zero
    weights and h = 0 reduce the step to sigmoid(gate_z_u) * act(cand_z), so with cand_z = 20
    (tanh = 1 exactly) the output is sigmoid(gate_z_u), and with gate_z_u = 100 (sigmoid = 1) it is
    tanh(cand_z)."""
    n, dt = x.numel(), x.dtype
    x = x.to(device)
    h = torch.zeros(1, 1, 1, n, dtype=dt, device=device)
    wg = torch.zeros(2, 1, 3, 3, dtype=dt, device=device)
    wc = torch.zeros(1, 1, 3, 3, dtype=dt, device=device)
    gz = torch.stack([x, torch.zeros_like(x)]).view(1, 2, 1, n)
    sig = sgru_step(h, gz, torch.full((1, 1, 1, n), 20.0, dtype=dt, device=device), wg, wc,
                    backend="native")
    gz = torch.stack([torch.full_like(x, 100.0), torch.zeros_like(x)]).view(1, 2, 1, n)
    tanh = sgru_step(h, gz, x.view(1, 1, 1, n), wg, wc, backend="native")
    return sig.flatten().cpu(), tanh.flatten().cpu()


def _ulps(got: torch.Tensor, exact: torch.Tensor, dtype: torch.dtype) -> float:
    mag = exact.abs().clamp_min(torch.finfo(dtype).tiny)
    ulp = torch.finfo(dtype).eps * torch.exp2(torch.floor(torch.log2(mag)))
    return ((got.double() - exact).abs() / ulp).max().item()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype, max_ulps", [(torch.float32, 4), (torch.bfloat16, 1)])
def test_sigmoid_and_tanh_accuracy_in_ulp(device, dtype, max_ulps):
    """fp32: within 4 ulp of float64 (the CPU kernel's math is ~3; CUDA's expf/tanhf are within 2
    ulp each). bf16 uses the reduced-accuracy variant on CPU (~1e-4 relative): its results must
    still be within 1 bf16 ulp."""
    x = torch.cat([torch.linspace(-80, 30, 40000), torch.logspace(-30, 0, 2000),
                   -torch.logspace(-30, 0, 2000)]).to(dtype)
    sig, tanh = _kernel_sigmoid_tanh(x, device)
    xd = x.double()
    assert _ulps(sig, torch.sigmoid(xd), dtype) <= max_ulps
    assert _ulps(tanh, torch.tanh(xd), dtype) <= max_ulps
    special = torch.tensor([float("inf"), float("-inf"), float("nan"), 0.0, -0.0], dtype=dtype)
    sig, tanh = _kernel_sigmoid_tanh(special, device)
    assert sig[:2].tolist() == [1.0, 0.0] and sig[2].isnan() and sig[3:].tolist() == [0.5, 0.5]
    assert tanh[:2].tolist() == [1.0, -1.0] and tanh[2].isnan() and tanh[3:].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_meets_the_tolerances(capability):
    """The gate and update passes in scalar, 8-lane AVX2 and 16-lane AVX-512 code
    (ATEN_CPU_CAPABILITY picks one): sigmoid/tanh in ulp with their special values, steps of
    every dtype, hid 24 and 5 (vector tails of both widths), misaligned data and NaN; and the fp32
    Winograd step in the same width (AVX2 or AVX-512; the portable width has none)."""
    run_under_capability(capability, """
        import pytest, torch
        import test_sgru_step as t
        t.test_sigmoid_and_tanh_accuracy_in_ulp("cpu", torch.float32, 4)
        t.test_sigmoid_and_tanh_accuracy_in_ulp("cpu", torch.bfloat16, 1)
        for dtype in t.DTYPES:
            for hid in (16, 24):
                for cand in ("tanh", "relu"):
                    args = t.make(2, hid, 5, 7, dtype)
                    t.assert_close_to_fp64(t.sgru_step(*args, cand, backend="native"), args, cand)
            t.test_scalar_paths_odd_hid_and_misaligned_data("cpu", dtype)
        for cand in ("tanh", "relu"):
            t.test_nan_propagates_like_the_reference("cpu", cand)
        if t.WINOGRAD_AVX512 or t.CPU_AVX2:  # the Winograd step in this width (not "default")
            mp = pytest.MonkeyPatch()
            for mode in ("auto", "winograd2"):
                for shape in ((1, 64, 64, 64), (2, 16, 13, 11), (1, 128, 3, 10)):
                    t.test_winograd_matches_float64_and_the_direct_path(mp, mode, "tanh", shape)
                t.test_winograd_layouts_and_non_contiguous_inputs(mp, mode)
            for where in ("h", "h_inf", "gate_z_r", "weight"):
                t.test_winograd_non_finite_values_fall_back_to_the_direct_path(mp, where)
            t.test_winograd_rollout_matches_float64(mp, "auto", "relu")
            for dtype in (torch.bfloat16, torch.float16):
                t.test_half_types_through_the_widened_winograd_step(mp, dtype, "tanh")
            mp.undo()
        print("ok")
    """)


@pytest.mark.parametrize("env", [{"ATEN_CPU_CAPABILITY": "default"},
                                 {"PRIORMOTION_SGRU_CONV": "aten"}], ids=["scalar", "aten_conv"])
def test_portable_paths_in_a_fresh_process(env):
    """ATEN_CPU_CAPABILITY=default takes the scalar passes, PRIORMOTION_SGRU_CONV=aten the
    at::conv2d convolutions (builds without oneDNN): both must meet the same tolerances."""
    code = textwrap.dedent("""
        import torch, sys
        sys.path.insert(0, "tests")
        from test_sgru_step import make, make_sgru, assert_close_to_fp64
        from priormotion_rt.ops.sgru_step import sgru_forward, sgru_step
        for dtype in (torch.float32, torch.bfloat16, torch.float16):
            for cand in ("tanh", "relu"):
                args = make(2, 24, 5, 7, dtype)
                assert_close_to_fp64(sgru_step(*args, cand, backend="native"), args, cand)
        m = make_sgru(8, 16, 20, "tanh")
        z, h0 = torch.randn(2, 8, 5, 7), torch.randn(2, 16, 5, 7)
        with torch.no_grad():
            assert (sgru_forward(m, z, h0, backend="native") - m(z, h0)).abs().max() <= 1e-4
        print("ok")
    """)
    env = dict(os.environ, **env)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_weight_cache_follows_in_place_updates_and_new_tensors():
    h, gz, cz, wg, wc = make(1, 16, 6, 6)
    a = sgru_step(h, gz, cz, wg, wc, backend="native")
    wg.mul_(-1.5)  # same tensor, new version: must be repacked
    b = sgru_step(h, gz, cz, wg, wc, backend="native")
    assert_close_to_fp64(b, [h, gz, cz, wg, wc], "tanh")
    assert not torch.allclose(a, b)
    for _ in range(3):  # fresh tensors (possibly at a recycled address) with new values
        wc = torch.randn_like(wc) * 0.1
        assert_close_to_fp64(sgru_step(h, gz, cz, wg, wc, backend="native"), [h, gz, cz, wg, wc],
                             "tanh")
    with torch.inference_mode():  # inference tensors have no version counter: packed per call
        args = [t.clone() for t in (h, gz, cz, wg, wc)]
        assert_close_to_fp64(sgru_step(*args, backend="native"), args, "tanh")


# ------------------------------------------------------------------------------------------------
# The fp32 Winograd path (CPU, AVX-512, hid a multiple of 16 in [16, 128]; the default there) against
# float64 and against the direct oneDNN path. PRIORMOTION_SGRU_CONV is read on every call:
# "direct" = oneDNN direct convolutions, "winograd4" = F(4x4, 3x3) (the default, "auto"),
# "winograd2" = F(2x2, 3x3).
# Measured max |error| vs float64 of one step (2 cores, Sapphire Rapids), design shape B=1, hid 64,
# 64 x 64, model-like inputs (make_model_like below; tanh / relu):
#   eager fp32 1.6e-7 / 1.9e-7, direct 3.1e-7 / 2.7e-7, F(2x2) 1.9e-7 / 1.7e-7, F(4x4) 7.2e-7 / 7.4e-7;
#   with 2x the init weights (make_sgru's):   F(4x4) 2.4e-6 / 2.5e-6 (20-step rollout: 2.4e-6 / 2.5e-6)
#   with make()'s larger test weights and |h| up to 4: F(4x4) 9.5e-6 / 1.7e-5, F(2x2) 1.3e-6 / 1.8e-6,
# so the design-shape test uses the model-like inputs and step_atol stays 2e-5 for every path.
# The kernel's own condition (sgru_step_kernel.cpp: use_winograd): its AVX-512 kernels (ATen's
# AVX-512 capability and AVX512-F/BW/VL/DQ/BF16) or its AVX2 ones (CPU_AVX2: AVX2/FMA/F16C and
# ATen's capability AVX2 or above). test_every_vector_width_meets_the_tolerances runs the Winograd
# cases below once per width.
WINOGRAD_AVX512 = (torch.backends.cpu.get_cpu_capability() == "AVX512" and
                   {"avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_bf16"} <= cpu_flags())
WINOGRAD = pytest.mark.skipif(
    not (WINOGRAD_AVX512 or CPU_AVX2),
    reason="the Winograd path needs our AVX-512 kernels (ATen's AVX-512 capability and "
           "AVX512-F/BW/VL/DQ/BF16) or the AVX2 ones (AVX2/FMA/F16C, capability AVX2 or above)")


def make_model_like(b, hid, h, w, seed=0):
    """Inputs of the magnitudes an SGRU sees: weights uniform in +-2/sqrt(fan_in) (twice PyTorch's
    conv init, as make_sgru), fan_in = 9 * (hid + hid/2 latent channels); |h| <= 1; z terms ~0.5."""
    g = torch.Generator().manual_seed(seed)
    bound = 2 * (9 * (hid + hid // 2)) ** -0.5
    return [(0.5 * torch.randn(b, hid, h, w, generator=g)).clamp(-1, 1),
            0.5 * torch.randn(b, 2 * hid, h, w, generator=g),
            0.5 * torch.randn(b, hid, h, w, generator=g),
            bound * (2 * torch.rand(2 * hid, hid, 3, 3, generator=g) - 1),
            bound * (2 * torch.rand(hid, hid, 3, 3, generator=g) - 1)]


def step_with(monkeypatch, mode, args, candidate="tanh"):
    monkeypatch.setenv("PRIORMOTION_SGRU_CONV", mode)
    return sgru_step(*args, candidate, backend="native")


@WINOGRAD
@pytest.mark.parametrize("mode", ["auto", "winograd2"])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("shape", [(1, 64, 64, 64), (2, 16, 13, 11), (1, 32, 6, 5), (3, 96, 7, 9),
                                   (1, 16, 1, 1), (2, 64, 4, 8), (1, 128, 3, 10)],
                         ids=lambda s: "x".join(map(str, s)))
def test_winograd_matches_float64_and_the_direct_path(monkeypatch, mode, candidate, shape):
    """Design shape, H and W not multiples of the tile (partial tiles, 1 x 1), B > 1, hid 16..128:
    each path within step_atol of float64, so within twice that of each other; and the two paths
    differ (the Winograd one did run)."""
    b, hid, hh, ww = shape
    args = (make_model_like if shape == (1, 64, 64, 64) else make)(b, hid, hh, ww)
    wino = step_with(monkeypatch, mode, args, candidate)
    direct = step_with(monkeypatch, "direct", args, candidate)
    assert_close_to_fp64(wino, args, candidate)
    assert_close_to_fp64(direct, args, candidate)
    assert (wino - direct).abs().max() <= 2 * TOL[torch.float32]["step_atol"]
    assert not torch.equal(wino, direct)


@WINOGRAD
@pytest.mark.parametrize("hid", [5, 24, 144])
def test_hid_outside_the_winograd_range_takes_the_direct_path(monkeypatch, hid):
    args = make(1, hid, 6, 7)
    assert torch.equal(step_with(monkeypatch, "auto", args), step_with(monkeypatch, "direct", args))


@WINOGRAD
@pytest.mark.parametrize("mode", ["auto", "winograd2"])
def test_winograd_layouts_and_non_contiguous_inputs(monkeypatch, mode):
    h, gz, cz, wg, wc = make(2, 32, 9, 10)
    monkeypatch.setenv("PRIORMOTION_SGRU_CONV", mode)
    base = sgru_step(*[t.contiguous(memory_format=CL) for t in (h, gz, cz)], wg, wc,
                     backend="native")
    assert_close_to_fp64(base, [h, gz, cz, wg, wc], "tanh")
    h_nc = torch.cat([h, h], 1)[:, 32:]
    gz_nc = gz.transpose(2, 3).contiguous().transpose(2, 3)
    cz_nc = torch.cat([cz, cz], 3)[..., :10]
    wg_nc = wg.permute(1, 0, 2, 3).contiguous().permute(1, 0, 2, 3)
    wc_nc = wc.transpose(2, 3).contiguous().transpose(2, 3)
    out = sgru_step(h_nc, gz_nc, cz_nc, wg_nc, wc_nc, backend="native")
    assert out.is_contiguous() and torch.equal(out, base)
    odd = [_misaligned_channels_last(t) for t in (h, gz, cz)]
    assert torch.equal(sgru_step(*odd, wg, wc, backend="native"), base)


@WINOGRAD
@pytest.mark.parametrize("where", ["h", "h_inf", "gate_z_r", "weight"])
def test_winograd_non_finite_values_fall_back_to_the_direct_path(monkeypatch, where):
    """The Winograd transforms would smear inf/NaN over whole tiles: a non-finite value in a
    convolution's input (h; rh through a NaN reset-gate input) or weights must give exactly the
    direct path's result, whose NaN/inf pattern is the reference's."""
    args = make(1, 16, 9, 10)
    if where == "h":
        args[0][0, 2, 4, 5] = float("nan")
    elif where == "h_inf":
        args[0][0, 7, 0, 9] = float("inf")
    elif where == "gate_z_r":
        args[1][0, 16 + 3, 6, 2] = float("nan")  # r of channel 3: rh NaN there
    else:
        args[3][5, 2, 1, 1] = float("inf")
    out = step_with(monkeypatch, "auto", args)
    direct = step_with(monkeypatch, "direct", args)
    ref = sgru_step_reference(*args)
    torch.testing.assert_close(out, direct, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(out.isnan(), ref.isnan())
    assert out.isnan().any() == (where != "weight")  # inf weights: +-inf gates, no NaN


@WINOGRAD
@pytest.mark.parametrize("mode", ["auto", "winograd2"])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
def test_winograd_rollout_matches_float64(monkeypatch, mode, candidate):
    monkeypatch.setenv("PRIORMOTION_SGRU_CONV", mode)
    m = make_sgru(16, 64, 10, candidate)
    g = torch.Generator().manual_seed(3)
    z, h0 = torch.randn(2, 16, 11, 9, generator=g), torch.randn(2, 64, 11, 9, generator=g)
    with torch.no_grad():
        out = sgru_forward(m, z, h0, backend="native")
        exact = make_sgru(16, 64, 10, candidate).double()(z.double(), h0.double())
        monkeypatch.setenv("PRIORMOTION_SGRU_CONV", "direct")
        direct = sgru_forward(m, z, h0, backend="native")
    tol = TOL[torch.float32]["rollout_atol"]
    assert (out.double() - exact).abs().max().item() <= tol
    assert (direct.double() - exact).abs().max().item() <= tol
    assert not torch.equal(out, direct)


# sgru_step_kernel.cpp: use_widened_winograd: bf16 / fp16 take the fp32 Winograd step under "auto"
# unless the CPU has AMX-BF16 tiles (oneDNN's bf16 convolutions are faster there).
CPU_AMX_BF16 = "amx_bf16" in cpu_flags()


@WINOGRAD
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
def test_half_types_through_the_widened_winograd_step(monkeypatch, dtype, candidate):
    """bf16 / fp16 through the fp32 Winograd step: one step equals the fp32 step on the same
    (widened) values rounded once; it and a rollout (each step's state rounded to the dtype) meet
    the half types' contract against float64, closer than the direct half path; "auto" takes it
    exactly where the CPU lacks AMX-BF16; a NaN still falls back to the direct path's result."""
    args = [a.to(dtype) for a in make_model_like(2, 32, 9, 11, seed=4)]
    wide = step_with(monkeypatch, "winograd4", args, candidate)
    assert torch.equal(wide, step_with(monkeypatch, "winograd4", [a.float() for a in args],
                                       candidate).to(dtype))
    direct = step_with(monkeypatch, "direct", args, candidate)
    assert_close_to_fp64(wide, args, candidate)
    exact = sgru_step_reference(*[a.double() for a in args], candidate)
    assert (wide.double() - exact).abs().max() <= (direct.double() - exact).abs().max()
    monkeypatch.delenv("PRIORMOTION_SGRU_CONV")
    auto = sgru_step(*args, candidate, backend="native")
    assert torch.equal(auto, direct if CPU_AMX_BF16 else wide)

    nan = [a.clone() for a in args]
    nan[0][1, 5, 3, 4] = float("nan")
    torch.testing.assert_close(step_with(monkeypatch, "winograd4", nan, candidate),
                               step_with(monkeypatch, "direct", nan, candidate), rtol=0, atol=0,
                               equal_nan=True)

    g = torch.Generator().manual_seed(5)
    z, h0 = torch.randn(2, 16, 11, 9, generator=g), (0.5 * torch.randn(2, 32, 11, 9, generator=g))
    z, h0 = z.to(dtype), h0.clamp(-1, 1).to(dtype)
    with torch.no_grad():
        m = make_sgru(16, 32, 12, candidate).to(dtype)
        exact = make_sgru(16, 32, 12, candidate).to(dtype).double()(z.double(), h0.double())
        ref = m(z, h0)  # plain PyTorch in the dtype
        outs = {}
        for mode in ("winograd4", "direct", None):
            if mode:
                monkeypatch.setenv("PRIORMOTION_SGRU_CONV", mode)
            else:
                monkeypatch.delenv("PRIORMOTION_SGRU_CONV")
            outs[mode] = sgru_forward(m, z, h0, backend="native")
    err = {k: (v.double() - exact).abs().max().item() for k, v in outs.items()}
    ref_err = (ref.double() - exact).abs().max().item()
    assert err["winograd4"] <= TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"], (err, ref_err)
    assert err["winograd4"] <= err["direct"], err
    assert torch.equal(outs[None], outs["direct"] if CPU_AMX_BF16 else outs["winograd4"])


@WINOGRAD
def test_winograd_empty_inputs(monkeypatch):
    monkeypatch.setenv("PRIORMOTION_SGRU_CONV", "auto")
    for b, hh, ww in [(0, 5, 7), (2, 0, 7), (2, 5, 0)]:
        args = make(b, 32, hh, ww)
        assert sgru_step(*args, backend="native").shape == (b, 32, hh, ww)
        m = make_sgru(4, 32, 2, "tanh")
        with torch.no_grad():
            r = sgru_forward(m, torch.randn(b, 4, hh, ww), torch.randn(b, 32, hh, ww),
                             backend="native")
        assert r.shape == (b, 2, 32, hh, ww)


# ------------------------------------------------------------------------------------------------
# Rollout

def make_sgru(latent, hid, steps, candidate, seed=0):
    torch.manual_seed(seed)
    m = SGRU(latent, hid, steps, candidate).eval()
    with torch.no_grad():  # larger than the default init so that the gates do move
        m.gates.weight.mul_(2.0)
        m.candidate.weight.mul_(2.0)
    return m


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("batch", [1, 2])
def test_rollout_matches_sgru_forward_and_cell_loop(device, candidate, batch):
    m = make_sgru(8, 16, 20, candidate).to(device)
    g = torch.Generator().manual_seed(1)
    z = torch.randn(batch, 8, 5, 7, generator=g).to(device)
    h0 = torch.randn(batch, 16, 5, 7, generator=g).to(device)
    with torch.no_grad():
        out = sgru_forward(m, z, h0, backend="native")
        fwd = m(z, h0)
        h, cells = h0, []
        for _ in range(20):
            h = m.cell(z, h)
            cells.append(h)
        cells = torch.stack(cells, 1)
        m64 = make_sgru(8, 16, 20, candidate).double().to(device)
        exact = m64(z.double(), h0.double())
    assert out.shape == (batch, 20, 16, 5, 7) and out[:, 7].is_contiguous(memory_format=CL)
    tol = TOL[torch.float32]["rollout_atol"]
    for other in (fwd, cells, exact):
        assert (out.double() - other.double()).abs().max().item() <= tol


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_rollout_low_precision(device, dtype):
    g = torch.Generator().manual_seed(2)
    z, h0 = torch.randn(2, 8, 5, 7, generator=g), torch.randn(2, 16, 5, 7, generator=g)
    z, h0 = z.to(dtype).to(device), h0.to(dtype).to(device)
    with torch.no_grad():
        ml = make_sgru(8, 16, 20, "tanh").to(dtype).to(device)
        exact = make_sgru(8, 16, 20, "tanh").to(dtype).double().to(device)(z.double(), h0.double())
        out = sgru_forward(ml, z, h0, backend="native")
        ref = ml(z, h0)
    err = (out.double() - exact).abs().max().item()
    ref_err = (ref.double() - exact).abs().max().item()
    assert err <= TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"], (err, ref_err)


@pytest.mark.parametrize("device", DEVICES)
def test_rollout_without_biases_zero_steps_and_empty_batch(device):
    m = make_sgru(4, 16, 3, "relu").to(device)
    z, h0 = torch.randn(1, 4, 5, 7).to(device), torch.randn(1, 16, 5, 7).to(device)
    with torch.no_grad():
        gw, cw = m.gates.weight, m.candidate.weight
        out = sgru_rollout(z, h0, gw, None, cw, None, 3, "relu", backend="native")
        ref = sgru_rollout_reference(z, h0, gw, None, cw, None, 3, "relu")
        assert (out - ref).abs().max() <= 1e-5
        empty = sgru_rollout(z, h0, gw, None, cw, None, 0, backend="native")
        assert empty.shape == (1, 0, 16, 5, 7)
        e = sgru_rollout(z[:0], h0[:0], gw, m.gates.bias, cw, m.candidate.bias, 3, backend="native")
        assert e.shape == (0, 3, 16, 5, 7)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("shape", [(0, 5, 7), (2, 0, 7), (2, 5, 0)], ids=["B0", "H0", "W0"])
def test_empty_inputs(device, shape):
    b, hh, ww = shape
    args = make(b, 16, hh, ww, device=device)
    out = sgru_step(*args, backend="native")
    assert out.shape == (b, 16, hh, ww) and out.device == args[0].device
    m = make_sgru(4, 16, 3, "tanh").to(device)
    z, h0 = torch.randn(b, 4, hh, ww).to(device), torch.randn(b, 16, hh, ww).to(device)
    with torch.no_grad():
        r = sgru_forward(m, z, h0, backend="native")
        assert r.shape == (b, 3, 16, hh, ww) and r.device == h0.device
        assert sgru_forward(m, z, h0, steps=0, backend="native").shape == (b, 0, 16, hh, ww)


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_rollout_design_shape(device):
    m = make_sgru(32, 64, 20, "tanh").to(device)
    z, h0 = torch.randn(1, 32, 64, 64).to(device), torch.randn(1, 64, 64, 64).to(device)
    with torch.no_grad():
        out = sgru_forward(m, z.contiguous(memory_format=CL), h0, backend="native")
        assert (out - m(z, h0)).abs().max() <= 1e-4


# ------------------------------------------------------------------------------------------------
# Dispatcher integration

def test_opcheck():
    for dtype in (torch.float32, torch.bfloat16):
        args = make(2, 16, 5, 7, dtype)
        torch.library.opcheck(torch.ops.priormotion.sgru_step, (*args, "tanh"))
        cl = [a.contiguous(memory_format=CL) for a in args[:3]]
        torch.library.opcheck(torch.ops.priormotion.sgru_step, (*cl, *args[3:], "relu"))
    m = make_sgru(4, 16, 3, "tanh")
    z, h0 = torch.randn(2, 4, 5, 7), torch.randn(2, 16, 5, 7)
    with torch.no_grad():
        w = (m.gates.weight.detach(), m.gates.bias.detach(), m.candidate.weight.detach(),
             m.candidate.bias.detach())
    torch.library.opcheck(torch.ops.priormotion.sgru_rollout, (z, h0, *w, 3, "tanh"))
    torch.library.opcheck(torch.ops.priormotion.sgru_rollout,
                          (z, h0, w[0], None, w[2], None, 2, "relu"))


def test_works_under_compile():
    args = make(1, 16, 8, 8)
    f = torch.compile(lambda *a: sgru_step(*a, "tanh", backend="native"), fullgraph=True,
                      backend="eager")
    assert torch.equal(f(*args), sgru_step(*args, backend="native"))
    f_auto = torch.compile(lambda *a: sgru_step(*a), fullgraph=True, backend="eager")
    assert torch.equal(f_auto(*args), sgru_step(*args, backend="native"))
    m = make_sgru(4, 16, 5, "tanh")
    z, h0 = torch.randn(1, 4, 8, 8), torch.randn(1, 16, 8, 8)
    with torch.no_grad():
        g = torch.compile(lambda a, b: sgru_forward(m, a, b, backend="native"), fullgraph=True,
                          backend="eager")
        assert torch.equal(g(z, h0), sgru_forward(m, z, h0, backend="native"))


def test_grad_is_refused_but_reference_trains():
    args = make(1, 16, 5, 7)
    args[3].requires_grad_()
    with pytest.raises(RuntimeError, match=r"inference-only.*backend='reference'"):
        sgru_step(*args, backend="native")
    with torch.no_grad():
        sgru_step(*args, backend="native")
    sgru_step(*args, backend="reference").sum().backward()
    assert args[3].grad is not None
    m = make_sgru(4, 16, 2, "tanh")
    with pytest.raises(RuntimeError, match=r"inference-only"):
        sgru_forward(m, torch.randn(1, 4, 5, 7), torch.randn(1, 16, 5, 7), backend="native")


def test_float64_uses_the_reference_in_auto_mode():
    args = make(1, 16, 5, 7, torch.float64)
    assert torch.equal(sgru_step(*args), sgru_step_reference(*args))
    with pytest.raises(RuntimeError, match=r"h must be float32, bfloat16 or float16"):
        sgru_step(*args, backend="native")


# ------------------------------------------------------------------------------------------------
# Bad input: every check, with the message it gives

def _step_bad(fn, match):
    return pytest.param(fn, match, id=match[:32])


@pytest.mark.parametrize("fn, match", [
    _step_bad(lambda a: (a[0][0], *a[1:]),
              r"h must be \(B, hid, H, W\) with hid >= 1, got \[16, 5, 7\]"),
    _step_bad(lambda a: (a[0][:, :0], a[1][:, :0], a[2][:, :0], a[3][:0, :0], a[4][:0, :0]),
              r"h must be \(B, hid, H, W\) with hid >= 1"),
    _step_bad(lambda a: (a[0].int(), *a[1:]), r"h must be float32, bfloat16 or float16, got .*Int"),
    _step_bad(lambda a: (a[0], a[1][:, :16], *a[2:]),
              r"gate_z must be \(B, 2\*hid, H, W\) = \(2, 32, 5, 7\), "
              r"got \[2, 16, 5, 7\] Float on cpu"),
    _step_bad(lambda a: (a[0], a[1].half(), *a[2:]), r"gate_z must have h's dtype and device"),
    _step_bad(lambda a: (a[0], a[1], a[2][..., :6], *a[3:]),
              r"cand_z must be \(B, hid, H, W\) = \(2, 16, 5, 7\), got \[2, 16, 5, 6\]"),
    _step_bad(lambda a: (*a[:2], a[2].bfloat16(), *a[3:]), r"cand_z must have h's dtype"),
    _step_bad(lambda a: (*a[:3], a[3][:16], a[4]),
              r"gate_weight must be \(2\*hid, hid, 3, 3\) = \(32, 16, 3, 3\), "
              r"got \[16, 16, 3, 3\]"),
    _step_bad(lambda a: (*a[:3], a[3].bfloat16(), a[4]), r"gate_weight must have h's dtype"),
    _step_bad(lambda a: (*a[:4], a[4][..., :1, :1]),
              r"cand_weight must be \(hid, hid, 3, 3\) = \(16, 16, 3, 3\), got \[16, 16, 1, 1\]"),
    _step_bad(lambda a: (*a[:4], a[4].half()), r"cand_weight must have h's dtype"),
])
def test_bad_step_inputs(fn, match):
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.sgru_step(*fn(make()), "tanh")


def test_bad_candidate():
    with pytest.raises(RuntimeError, match=r"candidate must be 'tanh' or 'relu', got 'sigmoid'"):
        sgru_step(*make(), "sigmoid", backend="native")
    with pytest.raises(ValueError, match=r"candidate must be 'tanh' or 'relu', got 'gelu'"):
        sgru_step(*make(), "gelu", backend="reference")
    m = make_sgru(4, 16, 2, "tanh")
    with pytest.raises(RuntimeError, match=r"candidate must be"):
        torch.ops.priormotion.sgru_rollout(torch.randn(1, 4, 5, 7), torch.randn(1, 16, 5, 7),
                                           m.gates.weight.detach(), None,
                                           m.candidate.weight.detach(), None, 2, "Tanh")


def _rollout_args():
    m = make_sgru(4, 16, 2, "tanh")
    return [torch.randn(2, 4, 5, 7), torch.randn(2, 16, 5, 7), m.gates.weight.detach().clone(),
            m.gates.bias.detach().clone(), m.candidate.weight.detach().clone(),
            m.candidate.bias.detach().clone(), 2]


def _swap(i, f):
    def g(a):
        a = list(a)
        a[i] = f(a[i])
        return a
    return g


@pytest.mark.parametrize("fn, match", [
    (_swap(1, lambda t: t[:, :0]), r"h0 must be \(B, hid, H, W\) with hid >= 1"),
    (_swap(1, lambda t: t.double()), r"h0 must be float32, bfloat16 or float16"),
    (_swap(0, lambda t: t[:1]),
     r"z must be \(B, latent>=1, H, W\) = \(2, latent, 5, 7\) .*got \[1, 4, 5, 7\]"),
    (_swap(0, lambda t: t[:, :0]), r"z must be \(B, latent>=1, H, W\)"),
    (_swap(0, lambda t: t.half()), r"z must have h0's dtype and device"),
    (_swap(2, lambda t: t[:, 1:]),
     r"gate_weight must be \(2\*hid, latent\+hid, 3, 3\) = \(32, 20, 3, 3\), got \[32, 19, 3, 3\]"),
    (_swap(2, lambda t: t.half()), r"gate_weight must have h0's dtype and device"),
    (_swap(3, lambda t: t[:16]), r"gate_bias must be \(32,\) or None, got \[16\]"),
    (_swap(3, lambda t: t.half()), r"gate_bias must have h0's dtype and device"),
    (_swap(4, lambda t: t[:8]),
     r"cand_weight must be \(hid, latent\+hid, 3, 3\) = \(16, 20, 3, 3\), got \[8, 20, 3, 3\]"),
    (_swap(5, lambda t: t[None]), r"cand_bias must be \(16,\) or None, got \[1, 16\]"),
    (_swap(6, lambda s: -1), r"steps must be >= 0, got -1"),
])
def test_bad_rollout_inputs(fn, match):
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.sgru_rollout(*fn(_rollout_args()), "tanh")


# ------------------------------------------------------------------------------------------------
# CUDA only: the CPU op as a second oracle, devices, dispatcher integration on CUDA, CUDA graphs

@cuda_only
@pytest.mark.parametrize("arg, name", [(1, "gate_z"), (2, "cand_z"), (4, "cand_weight")])
def test_device_mismatch(arg, name):
    args = make(device="cuda")
    args[arg] = args[arg].cpu()
    with pytest.raises(RuntimeError, match=rf"{name} must have h's dtype and device"):
        torch.ops.priormotion.sgru_step(*args, "tanh")
    args = make()
    args[arg] = args[arg].cuda()  # a CUDA tensor among CPU ones reaches the CUDA kernel
    with pytest.raises(RuntimeError, match=rf"{name} must have h's dtype and device"):
        torch.ops.priormotion.sgru_step(*args, "tanh")


@cuda_only
@pytest.mark.parametrize("arg, match", [(0, r"z must have h0's dtype and device"),
                                        (3, r"gate_bias must have h0's dtype and device"),
                                        (4, r"cand_weight must have h0's dtype and device")])
def test_rollout_device_mismatch(arg, match):
    a = [t.cuda() if isinstance(t, torch.Tensor) else t for t in _rollout_args()]
    a[arg] = a[arg].cpu()
    with pytest.raises(RuntimeError, match=match):
        torch.ops.priormotion.sgru_rollout(*a, "tanh")


@cuda_only
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
def test_cuda_matches_cpu_op_and_float64(dtype, candidate):
    """The CUDA and CPU kernels each within the table's tolerance of float64, hence of each
    other; the design-like hid = 64 takes the vector path."""
    args = make(2, 64, 9, 11, dtype)
    cpu = sgru_step(*args, candidate, backend="native")
    cuda = sgru_step(*[a.cuda() for a in args], candidate, backend="native").cpu()
    assert_close_to_fp64(cuda, args, candidate)
    assert_close_to_fp64(cpu, args, candidate)
    m = make_sgru(8, 16, 20, candidate).to(dtype)
    g = torch.Generator().manual_seed(3)
    z = torch.randn(2, 8, 6, 9, generator=g).to(dtype)
    h0 = torch.randn(2, 16, 6, 9, generator=g).to(dtype)
    with torch.no_grad():
        exact = make_sgru(8, 16, 20, candidate).to(dtype).double()(z.double(), h0.double())
        ref_err = (m(z, h0).double() - exact).abs().max().item()
        cpu = sgru_forward(m, z, h0, backend="native")
        cuda = sgru_forward(m.cuda(), z.cuda(), h0.cuda(), backend="native").cpu()
    if dtype == torch.float32:
        bound = TOL[dtype]["rollout_atol"]
    else:
        bound = TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"]
    for out in (cuda, cpu):
        assert (out.double() - exact).abs().max().item() <= bound
    assert (cuda.double() - cpu.double()).abs().max().item() <= 2 * bound


def _rollout_inputs_cuda(dtype=torch.float32, b=2, hh=6, ww=9):
    m = make_sgru(8, 16, 5, "tanh").to(dtype).cuda()
    g = torch.Generator().manual_seed(4)
    z = torch.randn(b, 8, hh, ww, generator=g).to(dtype).cuda()
    h0 = torch.randn(b, 16, hh, ww, generator=g).to(dtype).cuda()
    w = tuple(p.detach() for p in (m.gates.weight, m.gates.bias, m.candidate.weight,
                                   m.candidate.bias))
    return z, h0, w


@cuda_only
def test_cuda_opcheck():
    for dtype in (torch.float32, torch.float16):
        args = make(2, 16, 5, 7, dtype, "cuda")
        torch.library.opcheck(torch.ops.priormotion.sgru_step, (*args, "tanh"))
        cl = [a.contiguous(memory_format=CL) for a in args[:3]]
        torch.library.opcheck(torch.ops.priormotion.sgru_step, (*cl, *args[3:], "relu"))
    z, h0, w = _rollout_inputs_cuda()
    torch.library.opcheck(torch.ops.priormotion.sgru_rollout, (z, h0, *w, 3, "tanh"))
    torch.library.opcheck(torch.ops.priormotion.sgru_rollout,
                          (z, h0, w[0], None, w[2], None, 2, "relu"))


@cuda_only
def test_cuda_under_torch_compile_fullgraph():
    """Inductor (the default backend) around the op, fullgraph: the same bits as eager."""
    args = make(1, 16, 8, 8, device="cuda")
    f = torch.compile(lambda *a: sgru_step(*a, "tanh", backend="native"), fullgraph=True)
    assert torch.equal(f(*args), sgru_step(*args, backend="native"))
    z, h0, w = _rollout_inputs_cuda()
    roll = lambda a, b: sgru_rollout(a, b, *w, 5, "tanh", backend="native")  # noqa: E731
    g = torch.compile(roll, fullgraph=True)
    with torch.no_grad():
        assert torch.equal(g(z, h0), roll(z, h0))
        # A consumer of the permuted result inside the graph sees the eager layout.
        k = torch.compile(lambda a, b: roll(a, b)[:, -1] * 2, fullgraph=True)
        assert torch.equal(k(z, h0), roll(z, h0)[:, -1] * 2)


@cuda_only
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_graph_capture_and_replay(dtype):
    """Capture step and rollout (no host sync, every launch on the capturing stream, no per-call
    state), refill the static inputs in place, replay: the same bits as eager on the new inputs."""
    z, h0, w = _rollout_inputs_cuda(dtype)
    args = make(2, 16, 6, 9, dtype, "cuda")
    step = lambda: torch.ops.priormotion.sgru_step(*args, "tanh")  # noqa: E731
    roll = lambda: torch.ops.priormotion.sgru_rollout(z, h0, *w, 5, "relu")  # noqa: E731
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):  # warm-up off the default stream (cuDNN plans, allocator)
        for _ in range(2):
            step(), roll()
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out_step, out_roll = step(), roll()
    for t, seed in ((z, 5), (h0, 6), (args[0], 7), (args[1], 8)):
        t.copy_(torch.randn(t.shape, generator=torch.Generator().manual_seed(seed)).to(t))
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out_step, step()) and torch.equal(out_roll, roll())
    assert out_roll.stride() == roll().stride()


@cuda_only
def test_cuda_runs_on_the_current_stream_and_device():
    args = make(2, 16, 6, 9, device="cuda")
    base = sgru_step(*args, backend="native")
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        out = sgru_step(*args, backend="native")
    s.synchronize()
    assert torch.equal(out, base)
    if torch.cuda.device_count() > 1:  # the CUDAGuard: inputs on cuda:1 while cuda:0 is current
        other = [a.to("cuda:1") for a in args]
        with torch.cuda.device(0):
            out1 = sgru_step(*other, backend="native")
        assert out1.device == torch.device("cuda:1") and torch.equal(out1.cpu(), base.cpu())


# ------------------------------------------------------------------------------------------------
# The fused CUDA rollout (fp16/bf16, hid 64: one persistent kernel, sgru_rollout_fused.h)

FUSED_KERNEL = "fused_rollout_kernel"


def _fused_inputs(dtype, b, hh, ww, steps, candidate, seed=0):
    """The design's SGRU (latent 32, hid 64) in `dtype` on CUDA and its float64 twin."""
    m = make_sgru(32, 64, steps, candidate, seed=seed).to(dtype).cuda()
    m64 = make_sgru(32, 64, steps, candidate, seed=seed).to(dtype).double().cuda()
    g = torch.Generator().manual_seed(seed + 1)
    z = torch.randn(b, 32, hh, ww, generator=g)
    h0 = 0.8 * torch.randn(b, 64, hh, ww, generator=g)
    return m, m64, z.to(dtype).cuda(), h0.to(dtype).cuda()


def _kernels_run(fn):
    """The names of the CUDA kernels fn() launches, and its result."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        out = fn()
        torch.cuda.synchronize()
    return [e.key for e in prof.key_averages()], out


def _under_sanitizer() -> bool:
    """Whether compute-sanitizer runs this process (it sets NV_SANITIZER_* variables and injects
    libsanitizer-collection.so)."""
    import os
    return any(k.startswith("NV_SANITIZER") for k in os.environ) or \
        "sanitizer" in os.environ.get("NVTX_INJECTION64_PATH", "")


def _rollout(m, z, h0, candidate):
    return sgru_rollout(z, h0, m.gates.weight, m.gates.bias, m.candidate.weight,
                        m.candidate.bias, m.steps, candidate, backend="native")


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("shape", [(1, 64, 64, 20), (2, 13, 21, 6), (3, 40, 72, 3)],
                         ids=["design", "partial-tiles", "more-tiles-than-ctas"])
def test_cuda_fused_rollout_matches_float64_and_the_per_step_path(dtype, candidate, shape,
                                                                 monkeypatch):
    """The fused kernel runs (and only it, after the z terms) and meets the tolerance table
    against float64; the per-step path ($PRIORMOTION_SGRU_FUSED=0) meets it too, so the two
    agree within twice the bound. Partial 8 x 8 tiles at the right and bottom edges, and more
    tiles than co-resident CTAs (each CTA loops over several), included. Repeats bit for bit."""
    b, hh, ww, steps = shape
    m, m64, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, candidate)
    with torch.no_grad():
        names, fused = _kernels_run(lambda: _rollout(m, z, h0, candidate))
        assert any(FUSED_KERNEL in n for n in names), names
        assert not any("reset_gate_kernel" in n or "update_kernel" in n for n in names), names
        assert torch.equal(fused, _rollout(m, z, h0, candidate))
        exact = m64(z.double(), h0.double())
        ref_err = (m(z, h0).double() - exact).abs().max().item()
        monkeypatch.setenv("PRIORMOTION_SGRU_FUSED", "0")
        names, per_step = _kernels_run(lambda: _rollout(m, z, h0, candidate))
        assert not any(FUSED_KERNEL in n for n in names), names
    assert fused.shape == (b, steps, 64, hh, ww) and fused.stride() == per_step.stride()
    bound = TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"]
    for out in (fused, per_step):
        assert (out.double() - exact).abs().max().item() <= bound, ref_err
    assert (fused.double() - per_step.double()).abs().max().item() <= 2 * bound


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("shape", [(1, 64, 64, 20), (2, 13, 21, 6), (1, 256, 256, 2)],
                         ids=["design", "partial-tiles", "more-tiles-than-clusters"])
def test_cuda_one_barrier_rollout_equals_the_two_barrier_kernel(dtype, candidate, shape, monkeypatch):
    """$PRIORMOTION_SGRU_PHASES=1: the rollout with one grid barrier a step (each tile's CTAs as a
    2-CTA cluster computing r on the tile's halo themselves and trading r * h through distributed
    shared memory; sgru_rollout_one_barrier.cu) computes every stored value as the default
    two-barrier kernel does: the same bits, on the design shape, partial tiles at the edges and
    more tiles than co-resident clusters. Where the device cannot launch it (before sm_90, or no
    cooperative launch in clusters) the two-barrier kernel runs and the test says so."""
    b, hh, ww, steps = shape
    m, _, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, candidate)
    monkeypatch.delenv("PRIORMOTION_SGRU_PHASES", raising=False)
    with torch.no_grad():
        want = _rollout(m, z, h0, candidate)
        monkeypatch.setenv("PRIORMOTION_SGRU_PHASES", "1")
        names, got = _kernels_run(lambda: _rollout(m, z, h0, candidate))
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("thread-block clusters need sm_90")
    if not _under_sanitizer():
        assert any("one_barrier_rollout_kernel" in n for n in names), names
    assert torch.equal(got, want), (got.float() - want.float()).abs().max()


@cuda_only
def test_cuda_fused_rollout_propagates_nan_like_the_reference():
    """A NaN in h0 spreads through both 3x3 convolutions of every step: the same cells are NaN as
    in the float64 reference (the NaN's growing neighbourhood, in every channel), the rest stays
    finite."""
    m, m64, z, h0 = _fused_inputs(torch.float16, 1, 24, 24, 4, "tanh")
    h0[0, 5, 11, 12] = float("nan")
    with torch.no_grad():
        fused = _rollout(m, z, h0, "tanh")
        exact = m64(z.double(), h0.double())
    assert fused.isnan().any() and torch.equal(fused.isnan(), exact.isnan())
    assert fused[fused.isnan().logical_not()].isfinite().all()


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_cuda_fused_rollout_in_a_cuda_graph(dtype):
    """Captured (a memset of the barrier counter and one cooperative kernel node), refilled and
    replayed twice: each replay equals the eager rollout of the new inputs bit for bit, so the
    barrier is cleared on every replay."""
    _graph_replays_equal_eager(dtype, warmups=2, refill_z=True)


def _graph_replays_equal_eager(dtype, warmups: int, refill_z: bool) -> None:
    """A design-shape rollout (2 images) captured after `warmups` side-stream runs, its inputs
    refilled (h0, and z where refill_z) and replayed twice: each replay equals the eager rollout of
    the new inputs bit for bit."""
    m, _, z, h0 = _fused_inputs(dtype, 2, 64, 64, 20, "tanh")
    roll = lambda: _rollout(m, z, h0, "tanh")  # noqa: E731
    with torch.no_grad():
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(warmups):
                roll()
        torch.cuda.current_stream().wait_stream(s)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = roll()
        for seed in (5, 6):
            g = torch.Generator().manual_seed(seed)
            if refill_z:
                z.copy_(torch.randn(z.shape, generator=g).to(z))
            h0.copy_(torch.randn(h0.shape, generator=g).to(h0))
            graph.replay()
            torch.cuda.synchronize()
            assert torch.equal(out, roll())


# ------------------------------------------------------------------------------------------------
# The CUDA rollout from precomputed step-invariant terms (sgru_rollout_terms.h: what the PriorMotion
# engine runs, its terms one conv of Z0 to 3 * hid channels, read in place as channel slices)


def _terms(m, z, extra=0):
    """The design SGRU's Z0 terms as the engine lays them out: one channels-last conv of z to
    [gate z | cand z] (+ `extra` unused channels in front), then both as channel slices of it; and
    the h halves of the weights, channels-last."""
    lat = z.shape[1]
    wz = torch.cat([m.gates.weight[:, :lat], m.candidate.weight[:, :lat]])
    bz = torch.cat([m.gates.bias, m.candidate.bias])
    if extra:
        wz = torch.cat([torch.zeros_like(wz[:extra]), wz])
        bz = torch.cat([torch.zeros_like(bz[:extra]), bz])
    zt = F.conv2d(z.contiguous(memory_format=CL), wz.contiguous(memory_format=CL), bz, padding=1)
    zt = zt.contiguous(memory_format=CL)
    g = m.gates.weight.shape[0]
    gz, cz = zt[:, extra:extra + g], zt[:, extra + g:]
    wg, wc = (w[:, lat:].contiguous(memory_format=CL) for w in (m.gates.weight, m.candidate.weight))
    return gz, cz, wg, wc


def _from_terms(h0, gz, cz, wg, wc, steps, candidate="tanh"):
    import priormotion_rt._C as ext  # the hook lives on the pybind11 module
    return ext._sgru_rollout_from_terms_cuda(h0, gz, cz, wg, wc, steps, candidate)


@cuda_only
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("candidate", ["tanh", "relu"])
@pytest.mark.parametrize("shape", [(1, 64, 64, 20), (2, 13, 21, 6)], ids=["design", "partial-tiles"])
def test_cuda_rollout_from_terms_reads_slices_in_place(dtype, candidate, shape, monkeypatch):
    """Terms as channel slices of one map give the same bits as the same terms made dense, on the
    fused kernel (fp16/bf16: it reads the slices in place, so no copy kernel runs) and on the
    per-step path (fp32, and $PRIORMOTION_SGRU_FUSED=0: it makes them dense); the result is
    sgru_rollout's shape and layout and meets the tolerance table against float64."""
    b, hh, ww, steps = shape
    m, m64, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, candidate)
    h0 = h0.contiguous(memory_format=CL)
    with torch.no_grad():
        gz, cz, wg, wc = _terms(m, z)
        assert not gz.is_contiguous(memory_format=CL) and gz.stride(3) == 192
        dense = _from_terms(h0, gz.contiguous(memory_format=CL), cz.contiguous(memory_format=CL),
                            wg, wc, steps, candidate)
        names, sliced = _kernels_run(lambda: _from_terms(h0, gz, cz, wg, wc, steps, candidate))
        assert torch.equal(sliced, dense)
        fused = dtype != torch.float32
        if not _under_sanitizer():  # (the sanitizer hides kernels from the profiler)
            assert any(FUSED_KERNEL in n for n in names) == fused, names
            # (the per-step path makes the terms dense, so only the fused kernel reads in place)
            assert any("copy" in n and "kernel" in n for n in names) == (not fused), names
        if fused:
            monkeypatch.setenv("PRIORMOTION_SGRU_FUSED", "0")
            per_step = _from_terms(h0, gz, cz, wg, wc, steps, candidate)
            assert torch.equal(per_step, _from_terms(h0, gz.contiguous(memory_format=CL),
                                                     cz.contiguous(memory_format=CL), wg, wc,
                                                     steps, candidate))
        op = _rollout(m, z, h0, candidate)
        exact = m64(z.double(), h0.double())
        ref_err = (m(z, h0).double() - exact).abs().max().item()
    assert sliced.shape == op.shape == (b, steps, 64, hh, ww) and sliced.stride() == op.stride()
    bound = (TOL[dtype]["rollout_atol"] if dtype == torch.float32
             else TOL[dtype]["ratio"] * ref_err + TOL[dtype]["floor"])
    assert (sliced.double() - exact).abs().max().item() <= bound, ref_err
    assert (sliced.double() - op.double()).abs().max().item() <= 2 * bound


@cuda_only
def test_cuda_rollout_from_terms_copies_unreadable_slices():
    """Slices the fused kernel cannot read in place (offsets of 4 and 10 bytes: not 16-byte
    aligned; pixel strides of 194 and 197: not multiples of 8) are made dense first: the same bits
    as dense terms."""
    m, _, z, h0 = _fused_inputs(torch.float16, 1, 16, 24, 3, "tanh")
    with torch.no_grad():
        for extra in (2, 5):
            gz, cz, wg, wc = _terms(m, z, extra=extra)
            dense = _from_terms(h0, gz.contiguous(memory_format=CL),
                                cz.contiguous(memory_format=CL), wg, wc, 3)
            assert torch.equal(_from_terms(h0, gz, cz, wg, wc, 3), dense)


@cuda_only
def test_cuda_rollout_from_terms_bad_inputs():
    """sgru_step's checks, by argument name; CPU tensors and negative steps are refused; empty
    maps and zero steps return sgru_rollout's empty shape."""
    m, _, z, h0 = _fused_inputs(torch.float16, 1, 8, 8, 2, "tanh")
    gz, cz, wg, wc = _terms(m, z)
    with pytest.raises(RuntimeError, match="gate_z must be"):
        _from_terms(h0, cz, cz, wg, wc, 2)
    with pytest.raises(RuntimeError, match="cand_weight must be"):
        _from_terms(h0, gz, cz, wg, wg, 2)
    with pytest.raises(RuntimeError, match="dtype and device"):
        _from_terms(h0, gz.float(), cz, wg, wc, 2)
    with pytest.raises(RuntimeError, match="must be a CUDA tensor"):
        _from_terms(h0.cpu(), gz.cpu(), cz.cpu(), wg.cpu(), wc.cpu(), 2)
    with pytest.raises(RuntimeError, match="steps must be >= 0"):
        _from_terms(h0, gz, cz, wg, wc, -1)
    with pytest.raises(RuntimeError, match="candidate must be"):
        _from_terms(h0, gz, cz, wg, wc, 2, "sigmoid")
    assert _from_terms(h0, gz, cz, wg, wc, 0).shape == (1, 0, 64, 8, 8)
    empty = [t[:0] for t in (h0, gz, cz)]
    assert _from_terms(*empty, wg, wc, 2).shape == (0, 2, 64, 8, 8)


@cuda_only
def test_cuda_fused_rollout_leaves_other_shapes_to_the_per_step_path():
    """fp32, hid other than 64 and misaligned views take the per-step path (no fused kernel)."""
    m32, _, z, h0 = _fused_inputs(torch.float32, 1, 16, 16, 2, "tanh")
    m16 = make_sgru(32, 16, 2, "tanh").half().cuda()
    zh, h16 = z.half(), torch.randn(1, 16, 16, 16, device="cuda").half()
    mh = make_sgru(32, 64, 2, "tanh").half().cuda()
    flat = torch.randn(1 * 64 * 16 * 16 + 1, device="cuda").half()
    h_odd = flat[1:].view(1, 16, 16, 64).permute(0, 3, 1, 2)  # channels-last, 2-byte offset
    with torch.no_grad():
        for mod, zz, hh in ((m32, z, h0), (m16, zh, h16), (mh, zh, h_odd)):
            names, out = _kernels_run(lambda: _rollout(mod, zz, hh, "tanh"))
            assert not any(FUSED_KERNEL in n for n in names), names
            assert (out.float() - mod(zz, hh).float()).abs().max().item() < 0.05


@cuda_only
def test_cuda_fused_rollouts_on_two_streams_at_once():
    """Two design-shape rollouts on two streams, queued so that they may run at the same time:
    each grid fills nearly every SM, so together they cannot all be resident. The cooperative
    launch guarantees each grid its co-residency (a grid barrier inside one cannot wait on CTAs
    the other keeps out), so both finish and equal their serial results. A deadlock would end in
    the barrier's watchdog trap after a minute, failing this test."""
    _two_streams_equal_serial(repeats=5)


def _two_streams_equal_serial(repeats: int) -> None:
    """Two design-shape rollouts queued `repeats` times on two streams each equal their serial
    result."""
    runs = [_fused_inputs(torch.float16, 1, 64, 64, 20, "tanh", seed=s) for s in (7, 8)]
    with torch.no_grad():
        serial = [_rollout(m, z, h0, "tanh") for m, _, z, h0 in runs]
        streams = [torch.cuda.Stream(), torch.cuda.Stream()]
        for s in streams:
            s.wait_stream(torch.cuda.current_stream())
        outs = [[], []]
        for _ in range(repeats):
            for i, (s, (m, _, z, h0)) in enumerate(zip(streams, runs)):
                with torch.cuda.stream(s):
                    outs[i].append(_rollout(m, z, h0, "tanh"))
        torch.cuda.synchronize()
    for i in range(2):
        assert all(torch.equal(o, serial[i]) for o in outs[i])


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(1, 64, 64, 20), (2, 13, 21, 6), (3, 40, 72, 3), (1, 8, 8, 4),
                                   (1, 9, 200, 5)],
                         ids=["design", "partial-tiles", "more-tiles-than-ctas", "one-tile", "one-row"])
def test_cuda_fused_rollout_neighbour_sync_equals_grid_barriers(dtype, shape, monkeypatch):
    """PRIORMOTION_SGRU_SYNC=neighbors (per-tile flags: a phase waits only for the 3 x 3 neighbour
    tiles it reads or overwrites) changes only when CTAs wait, not what they compute: the same bits
    as the grid barriers, for one tile, one row of tiles, partial tiles, several images and more
    tiles than co-resident CTAs (several tiles a CTA); a second run repeats them. A missing wait
    would read a neighbour's stale h or rh and differ; a deadlock ends in the watchdog's trap."""
    b, hh, ww, steps = shape
    m, _, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, "tanh", seed=3)
    with torch.no_grad():
        grid = _rollout(m, z, h0, "tanh")
        monkeypatch.setenv("PRIORMOTION_SGRU_SYNC", "neighbors")
        names, flags = _kernels_run(lambda: _rollout(m, z, h0, "tanh"))
        again = _rollout(m, z, h0, "tanh")
    # (Under compute-sanitizer the profiler sees no kernels: CUPTI takes one subscriber.)
    assert any(FUSED_KERNEL in n for n in names) or (not names and _under_sanitizer()), names
    assert torch.equal(flags, grid) and torch.equal(again, grid)


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(1, 64, 64, 20), (2, 13, 21, 6), (3, 40, 72, 3)],
                         ids=["design", "partial-tiles", "more-tiles-than-ctas"])
def test_cuda_fused_rollout_lean_barrier_equals_the_fenced_one(dtype, shape, monkeypatch):
    """The default grid barrier (its arrival as one red.release, no fence after the acquire poll)
    changes only how CTAs wait: the same bits as PRIORMOTION_SGRU_BARRIER=fenced (fence, add,
    poll, fence), repeated, and in a graph. A missing ordering would let a phase read a
    neighbour's stale h or rh."""
    b, hh, ww, steps = shape
    m, _, z, h0 = _fused_inputs(dtype, b, hh, ww, steps, "tanh", seed=4)
    with torch.no_grad():
        monkeypatch.setenv("PRIORMOTION_SGRU_BARRIER", "fenced")
        want = _rollout(m, z, h0, "tanh")
        monkeypatch.delenv("PRIORMOTION_SGRU_BARRIER")
        for _ in range(3):
            assert torch.equal(_rollout(m, z, h0, "tanh"), want)
    if shape[0] == 1:
        _graph_replays_equal_eager(dtype, warmups=1, refill_z=False)


@cuda_only
def test_cuda_fused_rollout_neighbour_sync_in_a_graph_and_on_two_streams(monkeypatch):
    """Neighbour sync captured (the memset clears every flag at each replay: a stale flag would let
    the second replay's phases run early) and two rollouts on two streams at once."""
    monkeypatch.setenv("PRIORMOTION_SGRU_SYNC", "neighbors")
    _graph_replays_equal_eager(torch.float16, warmups=1, refill_z=False)
    _two_streams_equal_serial(repeats=3)
