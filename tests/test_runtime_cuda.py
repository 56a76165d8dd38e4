# SPDX-License-Identifier: Apache-2.0
"""pm.Runtime on CUDA: the C++ engine's MotionNet and the graph-captured PriorMotion frame, every
precision, against the float64 reference (the tolerance table below); graph replay == eager;
pinned point staging; the caller's stream. All marked cuda (skipped without a GPU)."""
import numpy as np
import pytest
import torch

import priormotion_rt as pm
from priormotion_rt import engine
from priormotion_rt.models import MotionNet
from priormotion_rt.models.priormotion import build_priormotion

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]

LOW = {"fp16": torch.float16, "bf16": torch.bfloat16}
# Max abs error of increments / logits against float64. fp16/bf16: twice the reference model's own
# error in that precision on the same GPU + a small floor (the design rule).
ATOL = {"fp32": 1e-4, "tf32": 5e-2}


def _model(kind):
    torch.manual_seed(0)
    return (MotionNet() if kind == "motionnet" else build_priormotion(seed=3)).eval()


def _bev(kind, b=1):
    g = torch.Generator().manual_seed(2)
    n = 64 if kind == "motionnet" else 64
    return torch.rand(b, 5, n, n, 13, generator=g) < 0.05


def _outputs(model, bev, dtype, kind):
    m = _copy(model).to("cuda", dtype)
    with torch.inference_mode():
        x = bev.cuda().to(dtype)
        if kind == "motionnet":
            inc, cls, st = m(x)
            inc = inc.reshape(bev.shape[0], 20, 2, *bev.shape[2:4])
        else:
            o = m(x)
            inc, cls, st = o.increments, o.class_logits, o.state_logits
    return inc.double().cpu(), cls.double().cpu(), st.double().cpu()


def _copy(m):
    import copy
    return copy.deepcopy(m)


@pytest.mark.parametrize("kind", ["motionnet", "priormotion"])
@pytest.mark.parametrize("precision", ["fp32", "tf32", "fp16", "bf16"])
def test_cuda_runtime_within_the_table(kind, precision):
    model, bev = _model(kind), _bev(kind, b=2)
    with torch.backends.cudnn.flags(enabled=True, allow_tf32=False):
        ref = _outputs(model.double(), bev, torch.float64, kind)
        tol = ATOL.get(precision)
        if tol is None:
            low = _outputs(model.float(), bev, LOW[precision], kind)
            tol = 2 * max((a - b).abs().max().item() for a, b in zip(low, ref)) + 1e-3
    rt = pm.Runtime(model.float(), device="cuda", precision=precision)
    p = rt.predict_bev(bev)
    p2 = rt.predict_bev(bev)  # a replay of the captured graph
    assert torch.equal(p.displacement, p2.displacement) and torch.equal(p.keep_mask, p2.keep_mask)
    for got, want in zip((p.increments, p.category_logits, p.state_logits), ref):
        assert got.device.type == "cuda" and got.dtype == torch.float32
        assert (got.double().cpu() - want).abs().max().item() <= tol, (precision, tol)
    if kind == "priormotion":  # the default frame runs whole in the C++ PriorMotionEngine
        assert isinstance(rt.pm_engine, engine.CppPriorMotionPlan)
        assert any("CUDA graph captured" in line for line in rt.pm_engine.report())
        nop = rt.predict_bev(bev, use_prior=False)  # the Python path, graph-captured by GraphedFrame
        assert nop.increments.shape == p.increments.shape
        assert any("captured" in line for line in rt.graph_log), rt.graph_log
    else:
        assert isinstance(rt.plan, engine.CppMotionNetPlan)
        assert any("CUDA graph captured" in line for line in rt.plan.report())


@pytest.mark.parametrize("kind", ["motionnet", "priormotion"])
def test_graph_replay_equals_eager(kind):
    model, bev = _model(kind), _bev(kind)
    a = pm.Runtime(model, device="cuda", precision="fp16").predict_bev(bev)
    b = pm.Runtime(model, device="cuda", precision="fp16", cuda_graph=False).predict_bev(bev)
    assert torch.equal(a.increments, b.increments) and torch.equal(a.keep_mask, b.keep_mask)


@pytest.mark.parametrize("kind", ["motionnet", "priormotion"])
def test_points_through_the_engine_match_the_grid(kind):
    """predict/predict_many from raw points (the engine's run_points: one pinned copy, voxel scatter
    on the device, the graph replay) equal predict_bev of pm.voxelize's grid as bool (0/1 grids
    handed over as bool take the occupancy layers, as the points path does), with poses, frame
    after frame (the pinned buffer is reused), and with profile's per-stage timings; the uint8
    grid (dense first layers) agrees within fp16 rounding."""
    rng = np.random.default_rng(0)
    sweeps = [np.c_[rng.uniform(-30, 30, (2000, 2)), rng.uniform(-2, 1, (2000, 1))].astype(np.float32)
              for _ in range(5)]
    tf = np.tile(np.eye(4), (5, 1, 1))
    tf[:, 0, 3] = np.linspace(-1.5, 0, 5)
    rt = pm.Runtime(_model(kind), device="cuda", precision="fp16")
    want = rt.predict_bev(pm.voxelize(sweeps)[None].bool())
    want_tf = rt.predict_bev(pm.voxelize(sweeps, tf)[None].bool())
    dense = rt.predict_bev(pm.voxelize(sweeps)[None])
    assert (dense.increments - want.increments).abs().max() <= 2e-2 * want.increments.abs().max()
    for _ in range(3):
        got = rt.predict(sweeps)
        assert set(got.timings_ms) == {"voxelize+frame"}
        assert torch.equal(got.displacement, want.displacement)
        assert torch.equal(got.increments, want.increments)
        assert torch.equal(rt.predict(sweeps, tf).increments, want_tf.increments)
    # A batch of 2 against predict_bev of the same 2 grids (cuDNN may pick other algorithms for
    # batch 2 than for batch 1, so batch-1 outputs are not the reference here).
    many = rt.predict_many([sweeps, sweeps], transforms=[np.eye(4)[None].repeat(5, 0), tf])
    want_many = rt.predict_bev(torch.stack([pm.voxelize(sweeps), pm.voxelize(sweeps, tf)]).bool())
    assert many.displacement.shape[0] == 2
    assert torch.equal(many.increments, want_many.increments)
    assert torch.equal(many.displacement, want_many.displacement)
    on_device = rt.predict([torch.from_numpy(s).cuda() for s in sweeps])
    assert torch.equal(on_device.increments, want.increments)
    rt.profile = True
    prof = rt.predict(sweeps)
    assert set(prof.timings_ms) == {"voxelize", "frame"}
    assert torch.equal(prof.increments, want.increments)
    with pytest.raises(ValueError, match="transforms must be finite"):
        rt.predict(sweeps, np.full((5, 4, 4), np.nan))
    with pytest.raises(ValueError, match=r"sweeps\[2\] must be \(N, >=3\)"):
        rt.predict(sweeps[:2] + [sweeps[2][:, :2]] + sweeps[3:])


@pytest.mark.parametrize("kind", ["motionnet", "priormotion"])
def test_reuse_outputs_returns_the_graph_buffers(kind):
    """reuse_outputs=True: the same values as fresh outputs, from points and from grids, but the
    tensors are the captured frame's buffers, so the next frame of the shape overwrites them."""
    rng = np.random.default_rng(1)
    clouds = [[np.c_[rng.uniform(-30, 30, (1500, 2)), rng.uniform(-2, 1, (1500, 1))].astype(np.float32)
               for _ in range(5)] for _ in range(2)]
    model = _model(kind)
    fresh = pm.Runtime(model, device="cuda", precision="fp16")
    reuse = pm.Runtime(model, device="cuda", precision="fp16", reuse_outputs=True)
    assert reuse.reuse_outputs and not fresh.reuse_outputs
    for call in (lambda rt, c: rt.predict(c),
                 lambda rt, c: rt.predict_bev(pm.voxelize(c)[None].bool())):
        want = [call(fresh, c) for c in clouds]
        first = call(reuse, clouds[0])
        kept = first.increments.clone(), first.displacement.clone(), first.keep_mask.clone()
        second = call(reuse, clouds[1])
        assert torch.equal(kept[0], want[0].increments) and torch.equal(kept[1], want[0].displacement)
        assert torch.equal(kept[2], want[0].keep_mask)
        assert torch.equal(second.increments, want[1].increments)
        assert second.increments.data_ptr() == first.increments.data_ptr()  # one buffer
        assert torch.equal(first.increments, want[1].increments)  # overwritten, as documented
        a, b = call(fresh, clouds[0]), call(fresh, clouds[1])
        assert a.increments.data_ptr() != b.increments.data_ptr()


def test_frame_on_the_callers_stream_and_profile_timings():
    model, bev = _model("priormotion"), _bev("priormotion")
    rt = pm.Runtime(model, device="cuda", precision="fp16", profile=True)
    want = rt.predict_bev(bev)
    assert set(want.timings_ms) == {"frame"}
    s = torch.cuda.Stream()
    with torch.cuda.stream(s):
        got = rt.predict_bev(bev.cuda())
    s.synchronize()
    assert torch.equal(got.displacement, want.displacement)


@pytest.mark.parametrize("kind", ["motionnet", "priormotion"])
def test_fp32_engines_ignore_the_process_wide_tf32_flags(kind):
    """The engines set their own TF32 and cuDNN flags (the runtime wraps no flag context around
    them): with TF32 switched on process-wide, an fp32 engine's grid and raw-point frames stay
    within the fp32 tolerance of float64 (TF32 errors are ~1e-3), and the caller's flags come back
    unchanged."""
    model, bev = _model(kind), _bev(kind)
    with torch.backends.cudnn.flags(enabled=True, allow_tf32=False):
        ref = _outputs(model.double(), bev, torch.float64, kind)
    flags = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32,
             torch.backends.cudnn.benchmark)
    try:
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.benchmark = False
        rt = pm.Runtime(model.float(), device="cuda", precision="fp32")
        p = rt.predict_bev(bev)
        for got, want in zip((p.increments, p.category_logits, p.state_logits), ref):
            assert (got.double().cpu() - want).abs().max().item() <= ATOL["fp32"]
        assert (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32,
                torch.backends.cudnn.benchmark) == (True, True, False)
    finally:
        (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32,
         torch.backends.cudnn.benchmark) = flags
