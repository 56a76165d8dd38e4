# SPDX-License-Identifier: Apache-2.0
"""pm.Runtime: the prediction object, precisions, and bad input (small grids, random weights)."""
import numpy as np
import pytest
import torch

import priormotion_rt as pm
from priormotion_rt.models import MotionNet


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return MotionNet().eval()


@pytest.fixture(scope="module")
def bev():
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 5, 32, 48, 13, generator=g) < 0.05


def test_prediction_shapes_and_consistency(net, bev):
    rt = pm.Runtime(net, native_kernels=False)  # bit-exact with the reference model
    p = rt.predict_bev(bev)
    assert p.increments.shape == (2, 20, 2, 32, 48) and p.increments.dtype == torch.float32
    assert p.displacement.shape == (2, 20, 2, 32, 48)
    assert p.category_logits.shape == (2, 5, 32, 48) and p.state_logits.shape == (2, 2, 32, 48)
    assert p.keep_mask.shape == (2, 32, 48) and p.keep_mask.dtype == torch.bool
    assert p.hypotheses is None
    with torch.inference_mode():
        inc, cls, st = net(bev)
    assert torch.equal(p.increments, inc.view(2, 20, 2, 32, 48))
    assert torch.equal(p.category_logits, cls)
    cum = p.increments.double().cumsum(1).float()
    assert torch.equal(p.displacement, cum * p.keep_mask[:, None, None])
    assert set(p.timings_ms) == {"model", "postprocess"}


def test_default_runtime_runs_the_frozen_plan(net, bev):
    rt = pm.Runtime(net)
    assert rt.plan is not None  # CPU fp32: oneDNN prepacked plan
    p, ref = rt.predict_bev(bev), pm.Runtime(net, native_kernels=False).predict_bev(bev)
    for a, b in [(p.increments, ref.increments), (p.category_logits, ref.category_logits),
                 (p.state_logits, ref.state_logits)]:
        assert (a - b).abs().max() <= 1e-4


@pytest.mark.parametrize("dtype", [torch.bool, torch.uint8, torch.float32, torch.float16])
def test_bev_dtypes_agree(net, bev, dtype):
    # bool/uint8 0/1 grids take the sparse first convolution (occupancy_conv), float grids the
    # dense one: equal up to summation order.
    rt = pm.Runtime(net)
    ref = rt.predict_bev(bev)
    same = lambda a, b: (torch.equal(a, b) if dtype in (torch.bool, torch.uint8)  # noqa: E731
                         else (a - b).abs().max() <= 1e-5)
    p = rt.predict_bev(bev.to(dtype))
    assert same(p.increments, ref.increments)
    p_np = rt.predict_bev(bev.to(dtype).numpy() if dtype != torch.float16 else bev.numpy())
    assert torch.equal(p_np.increments, ref.increments) if dtype == torch.float16 else \
        same(p_np.increments, ref.increments)


def test_uint8_bev_with_counts_takes_the_dense_path(net, bev):
    # A uint8 grid holding values > 1 is not occupancy: the plan must multiply, as the model does.
    counts = bev.to(torch.uint8) * 3
    ref = pm.Runtime(net, native_kernels=False).predict_bev(counts)
    p = pm.Runtime(net).predict_bev(counts)
    assert (p.increments - ref.increments).abs().max() <= 1e-4


def test_bf16_close_to_fp32(net, bev):
    ref = pm.Runtime(net).predict_bev(bev)
    p = pm.Runtime(_copy(net), precision="bf16").predict_bev(bev)
    assert p.increments.dtype == torch.float32
    err = (p.increments - ref.increments).abs().max() / ref.increments.abs().max()
    assert err < 0.1  # bf16 weights and activations through 26 conv layers: coarse but sane


def _copy(net):
    m = MotionNet().eval()
    m.load_state_dict(net.state_dict())
    return m


def test_predict_from_points(net):
    rt = pm.Runtime(net)
    g = np.random.default_rng(0)
    sweeps = [g.uniform(-40, 40, size=(500, 4)).astype(np.float32) for _ in range(5)]
    # The default grid is 256 x 256: use a small model grid by voxelizing ourselves for reference.
    p = rt.predict(sweeps)
    grid = pm.voxelize(sweeps)
    ref = rt.predict_bev(grid[None])
    assert torch.equal(p.increments, ref.increments) and torch.equal(p.keep_mask, ref.keep_mask)
    assert set(p.timings_ms) == {"voxelize", "model", "postprocess"}
    out = p.numpy()
    assert out["displacement"].shape == (1, 20, 2, 256, 256) and "hypotheses" not in out


def test_frames_leave_no_cyclic_garbage(net, bev):
    """A frame's Python creates no reference cycles, so a service's frame loop never waits on the
    cyclic garbage collector: from points and from grids on the CPU, and the CUDA engines' path
    (_predict_points, the engine call stubbed). Session 15: a class defined per timed stage left
    ~35 unreachable objects a frame and cost ~25 us of the ~40 us Python layer."""
    import gc

    rt = pm.Runtime(net)
    g = np.random.default_rng(1)
    sweeps = [g.uniform(-40, 40, size=(300, 4)).astype(np.float32) for _ in range(5)]
    last = rt.predict(sweeps)
    frame = (last.displacement, last.keep_mask, last.increments, last.category_logits,
             last.state_logits)

    class Stub:  # the C++ engine's run_points, replaced
        def run_points(self, pts, tf, copy_outputs=True):
            return frame

    stub = Stub()
    runs = [lambda: rt.predict(sweeps), lambda: rt.predict_bev(bev),
            lambda: rt._predict_points(stub, [sweeps], None)]
    for run in runs:
        run()  # warm: first-call caches are not garbage
    gc.collect()
    gc.disable()
    try:
        for run in runs:
            for _ in range(3):
                run()
            assert gc.collect() == 0, run
    finally:
        gc.enable()


@pytest.mark.parametrize("bad, err, match", [
    (lambda b: b[0], ValueError, r"bev must be \(B, 5, H, W, 13\), got \[5, 32, 48, 13\]"),
    (lambda b: b[:, :4], ValueError, r"bev must be \(B, 5, H, W, 13\)"),
    (lambda b: b[..., :12], ValueError, r"bev must be \(B, 5, H, W, 13\)"),
    (lambda b: b[:, :, :24], ValueError, r"multiples of 16"),
    (lambda b: b.to(torch.int32), TypeError, r"bev must be bool, uint8 or float, got torch.int32"),
    (lambda b: torch.where(b, float("nan"), 0.0), ValueError, r"NaN or infinite"),
    (lambda b: [1, 2, 3], TypeError, r"bev must be a torch.Tensor or numpy array"),
])
def test_bad_bev(net, bev, bad, err, match):
    with pytest.raises(err, match=match):
        pm.Runtime(net).predict_bev(bad(bev))


def test_reuse_outputs_is_a_cuda_graph_option(net, bev):
    """On the CPU (no captured graph) reuse_outputs changes nothing: fresh tensors each frame."""
    with pytest.raises(TypeError, match="reuse_outputs must be a bool"):
        pm.Runtime(net, reuse_outputs="yes")
    rt, ref = pm.Runtime(net, reuse_outputs=True), pm.Runtime(net)
    a, b = rt.predict_bev(bev), rt.predict_bev(bev)
    assert torch.equal(a.increments, ref.predict_bev(bev).increments)
    assert a.increments.data_ptr() != b.increments.data_ptr()


def test_bad_arguments(net, bev):
    with pytest.raises(ValueError, match="precision must be one of"):
        pm.Runtime(net, precision="int8")
    with pytest.raises(ValueError, match="tf32.*CUDA mode"):
        pm.Runtime(net, precision="tf32")
    with pytest.raises(ValueError, match="device must be cpu or cuda"):
        pm.Runtime(net, device="meta")
    with pytest.raises(ValueError, match="threads must be >= 1"):
        pm.Runtime(net, threads=0)
    rt = pm.Runtime(net)
    with pytest.raises(ValueError, match="MotionNet has no latent"):
        rt.predict_bev(bev, samples=2)
    with pytest.raises(ValueError, match="samples must be >= 0"):
        rt.predict_bev(bev, samples=-1)
    with pytest.raises(ValueError, match="sweeps must hold 5 point arrays"):
        rt.predict([np.zeros((3, 3), np.float32)] * 4)
    with pytest.raises(TypeError, match="sweeps must be a sequence"):
        rt.predict("sweeps.bin")
    with pytest.raises(pm.CheckpointError, match="checkpoint not found"):
        pm.Runtime("/nonexistent/model.pth")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_runtime_matches_cpu(net, bev):
    ref = pm.Runtime(net).predict_bev(bev)
    p = pm.Runtime(_copy(net), device="cuda").predict_bev(bev)
    assert (p.increments.cpu() - ref.increments).abs().max() < 1e-3
