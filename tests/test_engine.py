# SPDX-License-Identifier: Apache-2.0
"""The C++ engine's MotionNet (csrc/engine/): checkpoint loading without Python; on the CPU agreement
with the Python frozen plan (bit for bit: the same ops in the same order) and the reference; whole
frames (run_frame) on the CPU and CUDA (graph-captured) within the tolerance table."""
import copy
import threading

import numpy as np
import pytest
import torch

import priormotion_rt as pm
from priormotion_rt import _native
from priormotion_rt.frozen import FrozenMotionNet, supports_packing
from priormotion_rt.models import MotionNet

from conftest import DEVICES, assert_frames_repeat, randomise_bn

pytestmark = pytest.mark.skipif(
    not _native.available() or not hasattr(_native._C, "MotionNetEngine")
    or not supports_packing(torch.device("cpu"), torch.float32),
    reason="extension without the C++ engine, or torch without oneDNN")

# run_frame against the float64 reference frame: (increments/displacement atol, logits atol).
# fp16/bf16 are bounded by twice the reference model's own error in that precision (below).
FRAME_ATOL = {"fp32": 1e-4, "tf32": 5e-2}


def _engine(*args, **kw):
    return _native._C.MotionNetEngine(*args, **kw)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return randomise_bn(MotionNet(), seed=1, bias=False)


def _bev(b=1, h=64, w=48, seed=2):
    return torch.rand(b, 5, h, w, 13, generator=torch.Generator().manual_seed(seed)) < 0.08


@pytest.mark.parametrize("precision, dtype", [("fp32", torch.float32), ("bf16", torch.bfloat16)])
@pytest.mark.parametrize("phase_decoder", [None, True, False])
def test_equals_the_python_plan(net, precision, dtype, phase_decoder):
    if not supports_packing(torch.device("cpu"), dtype):
        pytest.skip(f"oneDNN lacks {dtype} here")
    bev = _bev(2)
    eng = _engine(net.state_dict(), precision, phase_decoder=phase_decoder)
    with torch.inference_mode():
        _, inc, cls, st = FrozenMotionNet(net, dtype, "cpu", phase_decoder=phase_decoder)(bev)
        e_inc, e_cls, e_st = eng.run(bev)
    assert e_inc.shape == (2, 20, 2, 64, 48) and e_inc.dtype == dtype
    assert torch.equal(e_inc, inc) and torch.equal(e_cls, cls) and torch.equal(e_st, st)


def test_widened_bf16_equals_the_python_plan_and_the_reference(net, monkeypatch):
    """PRIORMOTION_ONEDNN_WIDEN=1 (the default where oneDNN lacks bf16: common/onednn.h): every
    convolution on the float32 primitive, rounded to bf16 once. The engine still equals the
    Python plan (widened the same way) bit for bit, its frames are within the bf16 table, and the
    report says which route ran."""
    monkeypatch.setenv("PRIORMOTION_ONEDNN_WIDEN", "1")
    bev = _bev(2)
    eng = _engine(net.state_dict(), "bf16")
    assert "on widened BFloat16 operands" in "\n".join(eng.report())
    with torch.inference_mode():
        _, inc, cls, st = FrozenMotionNet(net, torch.bfloat16, "cpu")(bev)
        got = eng.run(bev)
    assert got[0].dtype == torch.bfloat16
    assert all(torch.equal(a, b) for a, b in zip(got, (inc, cls, st)))
    _check_run_frame(net, eng, "bf16", "cpu")


@pytest.mark.parametrize("device", DEVICES)
def test_fp32_matches_the_reference_and_float_bev(net, device):
    """bool grids take occupancy_conv (CPU and CUDA; 0/1 uint8 too on the CPU), float grids and
    uint8 counts the dense first convolution: all within fp32 rounding of the reference."""
    bev = _bev(1, 32, 32, seed=5)
    eng = _engine(net.state_dict(), "fp32", device)
    with torch.inference_mode():
        inc, cls, st = net(bev)
        for grid in (bev, bev.to(torch.uint8), bev.float(), bev.to(torch.uint8) * 2):
            ref = net(grid) if grid.dtype != torch.bool else (inc, cls, st)
            e_inc, e_cls, e_st = (t.cpu() for t in eng.run(grid.to(device)))
            assert (e_inc.reshape(-1, 2, 32, 32) - ref[0]).abs().max() <= 1e-4
            assert (e_cls - ref[1]).abs().max() <= 1e-4 and (e_st - ref[2]).abs().max() <= 1e-4


def test_loads_the_official_checkpoint_file(conformance_checkpoint, conformance):
    """The C++ unpickler reads the official training dict (module.-prefixed model_state_dict)."""
    eng = _engine(str(conformance_checkpoint), "fp32")
    rt = pm.Runtime(conformance_checkpoint)
    bev = torch.from_numpy(conformance["bev"][1:2])
    with torch.inference_mode():
        e_inc, e_cls, e_st = eng.run(bev)
    p = rt.predict_bev(bev)
    assert torch.equal(e_inc.float(), p.increments) and torch.equal(e_cls.float(), p.category_logits)
    assert np.abs(e_st.numpy() - conformance["state_logits"][1:2]).max() <= 1e-4


def test_threads_sharing_one_engine_agree(net):
    eng = _engine(net.state_dict(), "fp32")
    bevs = [_bev(1, 32, 32, seed=s) for s in range(4)]
    with torch.inference_mode():
        expected = [eng.run(b)[0].clone() for b in bevs]
    results = [None] * 4

    def work(i):
        with torch.inference_mode():
            results[i] = eng.run(bevs[i])[0].clone()
    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.equal(r, e) for r, e in zip(results, expected))


def test_bad_checkpoints_name_the_file_or_key(net, tmp_path):
    with pytest.raises(RuntimeError, match="cannot open the checkpoint file"):
        _engine(str(tmp_path / "missing.pth"))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(RuntimeError, match="not a torch.save zip archive"):
        _engine(str(junk))
    truncated = tmp_path / "truncated.pth"
    torch.save(net.state_dict(), truncated)
    truncated.write_bytes(truncated.read_bytes()[:100_000])
    with pytest.raises(RuntimeError, match="truncated.pth"):
        _engine(str(truncated))
    bev0 = _bev(1, 32, 32)
    want = _engine(net.state_dict()).run(bev0)
    ordered = tmp_path / "ordered.pth"  # an OrderedDict state_dict saved as is (libtorch cannot
    torch.save(net.state_dict(), ordered)  # rebuild it: read through engine/pickle_fixup.h)
    nested = tmp_path / "nested.pth"  # a training dict holding the OrderedDict
    torch.save({"model_state_dict": net.state_dict(), "epoch": 3}, nested)
    with torch.inference_mode():
        for f in (ordered, nested):
            assert all(torch.equal(a, b) for a, b in zip(_engine(str(f)).run(bev0), want))
    cut = tmp_path / "ordered_cut.pth"  # truncated inside the zip: an error naming the file
    cut.write_bytes(ordered.read_bytes()[:200_000])
    with pytest.raises(RuntimeError, match="ordered_cut.pth"):
        _engine(str(cut))
    plain = tmp_path / "plain.pth"
    torch.save({"model_state_dict": {f"module.{k}": v for k, v in net.state_dict().items()}}, plain)
    bev = _bev(1, 32, 32)
    with torch.inference_mode():
        assert torch.equal(_engine(str(plain)).run(bev)[0], _engine(net.state_dict()).run(bev)[0])
    sd = dict(net.state_dict())
    del sd["stpn.conv_pre_1.weight"]
    with pytest.raises(RuntimeError, match="missing key 'stpn.conv_pre_1.weight'"):
        _engine(sd)
    sd = dict(net.state_dict())
    sd["motion_pred.conv2.weight"] = torch.zeros(38, 32, 1, 1)
    with pytest.raises(RuntimeError, match="'motion_pred.conv2.weight' must have shape"):
        _engine(sd)
    with pytest.raises(RuntimeError, match="precision must be"):
        _engine(net.state_dict(), "int8")


def test_bad_bev(net):
    eng = _engine(net.state_dict(), "fp32")
    with pytest.raises(RuntimeError, match=r"bev must be \(B, 5, H, W, 13\)"):
        eng.run(torch.zeros(1, 4, 32, 32, 13, dtype=torch.bool))
    with pytest.raises(RuntimeError, match="multiples of 16"):
        eng.run(torch.zeros(1, 5, 30, 32, 13, dtype=torch.bool))


def test_runtime_runs_the_cpp_plan(net):
    from priormotion_rt.engine import CppMotionNetPlan
    rt = pm.Runtime(net)
    assert isinstance(rt.plan, CppMotionNetPlan)
    bev = _bev(1, 32, 32)
    with torch.inference_mode():
        _, inc, cls, st = FrozenMotionNet(net, torch.float32, "cpu")(bev)
    p = rt.predict_bev(bev)
    assert torch.equal(p.increments, inc.float()) and torch.equal(p.category_logits, cls)


def _reference_frame(net, bev, dtype, device):
    """The plain PyTorch frame: the reference model in `dtype` + motion_postprocess's reference."""
    from priormotion_rt.ops.motion_postprocess import motion_postprocess_reference
    m = copy.deepcopy(net).to(device, dtype)
    with torch.inference_mode():
        inc, cls, st = m(bev.to(device))
        inc = inc.reshape(bev.shape[0], 20, 2, *bev.shape[2:4]).double()
        disp, keep = motion_postprocess_reference(inc, cls.double(), st.double())
    return disp.double(), keep, inc, cls.double(), st.double()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "tf32", "fp16", "bf16"])
@pytest.mark.parametrize("cuda_graph", [True, False])
def test_run_frame_matches_the_reference(net, device, precision, cuda_graph):
    if device == "cpu" and (precision in ("tf32", "fp16") or not cuda_graph):
        pytest.skip("tf32 is CUDA only, fp16 has no fast CPU path, graphs are CUDA only")
    if device == "cpu" and not supports_packing(torch.device("cpu"), torch.bfloat16) \
            and precision == "bf16":
        pytest.skip("oneDNN lacks bf16 here")
    _check_run_frame(net, _engine(net.state_dict(), precision, device, cuda_graph=cuda_graph),
                     precision, device)


def _check_run_frame(net, eng, precision, device):
    bev = _bev(2, 32, 48, seed=11)
    ref = _reference_frame(net, bev, torch.float64, "cpu")
    for src in (bev, bev.to(device)):  # host input (pinned staging on CUDA) and device input
        with torch.inference_mode():
            disp, keep, inc, cls, st = eng.run_frame(src)
            disp2, *_ = eng.run_frame(src)  # the second call replays the captured graph
        assert disp.device.type == device and disp.dtype == torch.float32 and keep.dtype == torch.bool
        assert disp.shape == (2, 20, 2, 32, 48) and keep.shape == (2, 32, 48)
        assert torch.equal(disp, disp2)
        if precision in FRAME_ATOL:
            tol = FRAME_ATOL[precision]
        else:  # twice the reference model's own error in this precision, plus a small floor
            low = _reference_frame(net, bev, {"fp16": torch.float16, "bf16": torch.bfloat16}[precision],
                                   device)
            tol = 2 * (low[2].cpu() - ref[2]).abs().max().item() + 1e-3
        assert (inc.double().cpu() - ref[2]).abs().max() <= tol
        assert (cls.double().cpu() - ref[3]).abs().max() <= tol
        # Masks may differ only where the reference is within the tolerance of a decision.
        d = keep.cpu() != ref[1]
        if precision == "fp32":
            assert not d.any()
        both = ~d[:, None, None]
        assert (disp.double().cpu() - ref[0])[both.expand_as(ref[0])].abs().max() <= 20 * tol


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_cuda_phase_decoder_matches_the_reference(net, precision):
    """The phase decoder on CUDA (2x2 corner convs at low resolution + phase_shuffle, the skip half
    fused with the residual add; off by default there): frames within the same table."""
    eng = _engine(net.state_dict(), precision, "cuda", phase_decoder=True)
    _check_run_frame(net, eng, precision, "cuda")
    assert "phase_shuffle" in "\n".join(eng.report())


@pytest.mark.parametrize("device", DEVICES)
def test_phase_decoder_environment_sets_only_the_default(net, device, monkeypatch):
    """$PRIORMOTION_PHASE_DECODER=1/0 picks the decoder where the options leave it open (the
    engine then equals the Python plan of that route, bit for bit, on the CPU); an explicit
    phase_decoder wins; other values keep the built-in default (the phase decoder for CPU fp32)."""
    def route(env, **kw):
        if env is None:
            monkeypatch.delenv("PRIORMOTION_PHASE_DECODER", raising=False)
        else:
            monkeypatch.setenv("PRIORMOTION_PHASE_DECODER", env)
        eng = _engine(net.state_dict(), "fp32", device, **kw)
        rep = "\n".join(eng.report())
        return eng, "phase_shuffle" in rep
    assert route(None)[1] == (device == "cpu")
    assert route("1")[1] and not route("0")[1] and route("yes")[1] == (device == "cpu")
    assert not route("1", phase_decoder=False)[1] and route("0", phase_decoder=True)[1]
    if device == "cpu":
        bev = _bev(2)
        eng, _ = route("0")
        with torch.inference_mode():
            _, inc, cls, st = FrozenMotionNet(net, torch.float32, "cpu", phase_decoder=False)(bev)
            e_inc, e_cls, e_st = eng.run(bev)
        assert torch.equal(e_inc, inc) and torch.equal(e_cls, cls) and torch.equal(e_st, st)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_split_skips_match_the_reference(net, device, precision, monkeypatch):
    """$PRIORMOTION_SPLIT_SKIPS=1: each decoder conv as conv(up(low)) + conv(skip) (the skip halves
    on side streams on CUDA, in place on the CPU): frames within the same table as the default
    route, equal from the host and the device grid, graph replays equal eager frames; the report
    names the route. Split sums round differently, so the logits move, but by little."""
    if device == "cpu" and precision == "fp16":
        pytest.skip("fp16 has no fast CPU path")
    if device == "cpu" and precision == "bf16" and not supports_packing(torch.device("cpu"),
                                                                        torch.bfloat16):
        pytest.skip("oneDNN lacks bf16 here")
    monkeypatch.setenv("PRIORMOTION_SPLIT_SKIPS", "1")
    eng = _engine(net.state_dict(), precision, device, phase_decoder=False)
    _check_run_frame(net, eng, precision, device)
    assert "split ($PRIORMOTION_SPLIT_SKIPS=1)" in "\n".join(eng.report())
    if device == "cuda":
        eager = _engine(net.state_dict(), precision, device, phase_decoder=False, cuda_graph=False)
        bev = _bev(2, 32, 48, seed=12).cuda()
        with torch.inference_mode():
            for a, b in zip(eng.run_frame(bev), eager.run_frame(bev)):
                assert torch.equal(a, b)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cpu_frame_outputs_are_the_heads_widened(net, precision):
    """The CPU frame's float32 outputs have the same bits as run()'s engine-dtype logits widened,
    and as motion_postprocess of those (the displacement and mask), at batch 2."""
    if precision == "bf16" and not supports_packing(torch.device("cpu"), torch.bfloat16):
        pytest.skip("oneDNN lacks bf16 here")
    from priormotion_rt.ops import motion_postprocess
    eng = _engine(net.state_dict(), precision, "cpu")
    bev = _bev(2, 48, 80, seed=12)
    with torch.inference_mode():
        disp, keep, inc, cls, st = eng.run_frame(bev)
        r_inc, r_cls, r_st = eng.run(bev)
        want = r_inc.float(), r_cls.float(), r_st.float()
        w_disp, w_keep = motion_postprocess(*want)
    for got, ref in zip((inc, cls, st, disp, keep), (*want, w_disp, w_keep)):
        assert got.dtype == ref.dtype and got.shape == ref.shape and torch.equal(got, ref)


@pytest.mark.parametrize("device", DEVICES)
def test_run_frame_bad_input_names_the_argument(net, device):
    eng = _engine(net.state_dict(), "fp32", device)
    with pytest.raises(RuntimeError, match=r"bev must be \(B, 5, H, W, 13\)"):
        eng.run_frame(torch.zeros(1, 5, 32, 32, 12, dtype=torch.bool))
    with pytest.raises(RuntimeError, match="at least one sample"):
        eng.run_frame(torch.zeros(0, 5, 32, 32, 13, dtype=torch.bool))
    with pytest.raises(RuntimeError, match="NaN or infinite"):
        eng.run_frame(torch.full((1, 5, 32, 32, 13), float("nan")))
    with pytest.raises(RuntimeError, match="bool, uint8 or floating"):
        eng.run_frame(torch.zeros(1, 5, 32, 32, 13, dtype=torch.int32))
    if device == "cpu":
        with pytest.raises(RuntimeError, match="precision 'tf32' is a CUDA mode"):
            _engine(net.state_dict(), "tf32", "cpu")


def test_cuda_engine_refused_without_a_cuda_build(net):
    if _native._C.build_info()["with_cuda"]:
        pytest.skip("this build has CUDA")
    with pytest.raises(RuntimeError, match="no CUDA kernels"):
        _engine(net.state_dict(), "fp16", "cuda")


@pytest.mark.parametrize("device", DEVICES)
def test_report_says_what_runs_where(net, device):
    eng = _engine(net.state_dict(), "fp16" if device == "cuda" else "fp32", device)
    with torch.inference_mode():
        eng.run_frame(_bev(1, 32, 32))
    rep = "\n".join(eng.report())
    assert ("cuDNN" if device == "cuda" else "oneDNN") in rep
    assert "motion_postprocess" in rep and ("CUDA graph captured" in rep) == (device == "cuda")
    if device == "cuda":  # fp16: the fused stem (bool grid) and heads
        assert "priormotion::occupancy_stem" in rep and "priormotion::motion_heads" in rep


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
@pytest.mark.parametrize("cuda_graph", [True, False])
def test_skip_maxima_on_a_side_stream_change_no_bit(net, device, precision, cuda_graph,
                                                    monkeypatch):
    """Side streams (CUDA, the default; $PRIORMOTION_SIDE_STREAMS=0 turns them off): decoders
    8_1 and 7_1 take the frame maxima of x and x1 from a side stream (a parallel branch of the
    captured graph). The frame equals the serial one bit for bit, on a caller's stream too, and
    the report says so. The CPU ignores the setting."""
    if device == "cpu" and (precision == "fp16" or not cuda_graph):
        pytest.skip("the CPU case checks only that the setting is ignored")
    bev = _bev(2, 64, 48, seed=12)
    monkeypatch.setenv("PRIORMOTION_SIDE_STREAMS", "0")
    serial = _engine(net.state_dict(), precision, device, cuda_graph=cuda_graph)
    monkeypatch.delenv("PRIORMOTION_SIDE_STREAMS")
    side = _engine(net.state_dict(), precision, device, cuda_graph=cuda_graph)
    assert any("side stream" in line for line in side.report()) == (device == "cuda")
    assert not any("side stream" in line for line in serial.report())
    with torch.inference_mode():
        assert_frames_repeat(side, bev, serial.run_frame(bev), device)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_cuda_graph_priorities_change_no_bit(net, precision, monkeypatch):
    """Graph priorities (the default; $PRIORMOTION_GRAPH_PRIORITY=0 turns them off): the capture
    runs at high priority, the graph is instantiated with its nodes' priorities and launched by
    the engine itself. Scheduling only: the frames (captured, then replayed on a caller's stream)
    equal those of an engine without them bit for bit, and the report says which way each graph
    runs."""
    bev = _bev(2, 64, 48, seed=14)
    monkeypatch.setenv("PRIORMOTION_GRAPH_PRIORITY", "0")
    plain = _engine(net.state_dict(), precision, "cuda")
    with torch.inference_mode():
        want = [t.clone() for t in plain.run_frame(bev.cuda())]
    assert not any("per-node stream priorities" in line for line in plain.report())
    monkeypatch.delenv("PRIORMOTION_GRAPH_PRIORITY")
    eng = _engine(net.state_dict(), precision, "cuda")
    with torch.inference_mode():
        assert_frames_repeat(eng, bev, want, "cuda")
    assert any("per-node stream priorities" in line for line in eng.report()), eng.report()


@pytest.mark.cuda
def test_cuda_frame_runs_on_the_callers_stream(net):
    eng = _engine(net.state_dict(), "fp16", "cuda")
    bev = _bev(1, 32, 32).cuda()
    with torch.inference_mode():
        expected = eng.run_frame(bev)[0]
        s = torch.cuda.Stream()
        with torch.cuda.stream(s):
            out = eng.run_frame(bev)[0]
        s.synchronize()
    assert torch.equal(out, expected)


@pytest.mark.cuda
def test_several_cuda_engines_and_threads(net):
    engines = [_engine(net.state_dict(), "fp16", "cuda") for _ in range(2)]
    bevs = [_bev(1, 32, 32, seed=s).cuda() for s in range(4)]
    with torch.inference_mode():
        expected = [engines[0].run_frame(b)[0] for b in bevs]
    results = [None] * 4

    def work(i):
        with torch.inference_mode():
            results[i] = engines[i % 2].run_frame(bevs[i])[0]
            torch.cuda.current_stream().synchronize()
    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.equal(r, e) for r, e in zip(results, expected))


@pytest.mark.cuda
@pytest.mark.parametrize("entry", ["run_frame", "run_points"])
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_one_engine_on_two_streams_orders_its_frames(net, precision, entry):
    """Frames on two streams share the engine's buffers (graph input, output table, point
    staging). Frame a is queued on stream A behind a long sleep; frame b follows at once on the
    idle stream B. Without the engine's handoff, b's input copy and table write would run first
    and a would compute b or write b's tensors. Each frame must equal its own reference."""
    eng = _engine(net.state_dict(), precision, "cuda")
    if entry == "run_frame":
        inputs = [_bev(1, 32, 48, seed=s).cuda() for s in (6, 7)]
        run = eng.run_frame
    else:
        from priormotion_rt.pointio import load_sample  # the bundled nuScenes frame
        sweeps = [torch.from_numpy(p) for p in load_sample()]
        moved = [p.clone() for p in sweeps]
        for p in moved:
            p[:, 0] += 12.5
        inputs = [[sweeps], [moved]]
        run = eng.run_points
    with torch.inference_mode():
        refs = [[t.clone() for t in run(x)] for x in inputs]
        torch.cuda.synchronize()
        assert not torch.equal(refs[0][2], refs[1][2])
        sa, sb = torch.cuda.Stream(), torch.cuda.Stream()
        for _ in range(2):
            with torch.cuda.stream(sa):
                torch.cuda._sleep(50_000_000)  # ~30 ms of GPU time ahead of frame a
                fa = run(inputs[0])
            with torch.cuda.stream(sb):
                fb = run(inputs[1])
            torch.cuda.synchronize()
            for got, want in ((fa, refs[0]), (fb, refs[1])):
                assert all(torch.equal(g, w) for g, w in zip(got, want))


@pytest.mark.cuda
@pytest.mark.parametrize("outputs", ["default", "clone", "no_motion_outputs"])
@pytest.mark.parametrize("precision", ["fp16", "bf16", "fp32"])
def test_cuda_graph_replays_write_fresh_outputs(net, precision, outputs, monkeypatch):
    """A frame with fresh outputs gets new tensors equal to the graph's own outputs of that input,
    whatever came before. By default the graph's last kernel writes them itself (it reads where
    from a device table, pointed at new tensors before the replay): motion_heads' fused launch in
    fp16/bf16, motion_outputs' in fp32. With PRIORMOTION_GRAPH_OUTPUTS=clone, or with
    PRIORMOTION_MOTION_OUTPUTS=0 in fp32 (casts and motion_postprocess, no table kernel), they are
    clones and the buffers hold the last replay. After a
    written fresh frame the graph's buffers hold scratch: the graph's private pool gave their
    memory to earlier kernels' intermediates too, which is why copy_outputs=False buffers are valid
    only until the next frame. copy_outputs=False after fresh frames returns the same buffers,
    rewritten again, and leaves the last fresh frame's tensors alone.

    The graph is captured on a third input c, so the allocator's freed blocks (the capture's
    warm-up frames) hold c's outputs: a fresh tensor left unwritten cannot pass as a or b."""
    if outputs == "no_motion_outputs":
        monkeypatch.setenv("PRIORMOTION_MOTION_OUTPUTS", "0")  # read at the capture
    fused = outputs == "default" or (outputs == "no_motion_outputs" and precision != "fp32")
    if outputs == "clone":
        monkeypatch.setenv("PRIORMOTION_GRAPH_OUTPUTS", "clone")  # read at the capture
    else:
        monkeypatch.delenv("PRIORMOTION_GRAPH_OUTPUTS", raising=False)
    eng = _engine(net.state_dict(), precision, "cuda")
    a, b, c = (_bev(1, 32, 48, seed=s).cuda() for s in (3, 4, 5))
    with torch.inference_mode():
        fc = eng.run_frame(c)[2].clone()                               # captures
        fa = eng.run_frame(a)                                          # fresh outputs
        ga = [t.clone() for t in eng.run_frame(a, copy_outputs=False)]
        buf = eng.run_frame(b, copy_outputs=False)                     # the graph's buffers, b
        gb = [t.clone() for t in buf]
        fb = eng.run_frame(b)
        fa2 = eng.run_frame(a)                                         # the last replay: a
        torch.cuda.synchronize()
        buf_after = [t.clone() for t in buf]
        fb2 = eng.run_frame(b)               # fused: the launch now writes fb2's tensors
        buf2 = eng.run_frame(a, copy_outputs=False)  # ... and must write the buffers again
        torch.cuda.synchronize()
    rep = "\n".join(eng.report())
    assert ("fresh outputs written by its last kernel itself" in rep) == fused, rep
    assert ("fresh outputs are clones of the graph's buffers" in rep) == (not fused), rep
    assert not torch.equal(ga[2], gb[2]) and not torch.equal(ga[2], fc)  # different frames
    for frame, want in ((fa, ga), (fa2, ga), (fb, gb), (fb2, gb)):  # fb2: after buf2's replay too
        for got, ref in zip(frame, want):
            assert got.dtype == ref.dtype and got.shape == ref.shape and got.stride() == ref.stride()
            assert torch.equal(got, ref)
    ptrs = [{t.data_ptr() for t in f} for f in (fa, fb, fa2, fb2, buf)]
    assert all(not (p & q) for i, p in enumerate(ptrs) for q in ptrs[i + 1:])  # all distinct
    if not fused:  # the graph's buffers after fresh frames: rewritten by the last replay
        for got, ref in zip(buf_after, ga):
            assert torch.equal(got, ref)
    assert [t.data_ptr() for t in buf2] == [t.data_ptr() for t in buf]
    for got, ref in zip(buf2, ga):
        assert torch.equal(got, ref)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_cuda_conv_epilogue_changes_no_bit(net, precision, monkeypatch):
    """PackedConv's one-pass bias/add/ReLU epilogue on CUDA (engine/conv_epilogue.h: every fp32
    conv, and fp16 convs without a ReLU) gives ATen's bits: frames equal those with
    PRIORMOTION_CONV_EPILOGUE=aten (y.add_(bias), y.add_(add), y.relu_()), from the dense and the
    bool grid, and the report names it."""
    bevs = (_bev(1, 64, 48, seed=31), _bev(2, 32, 48, seed=32).float())

    def frames(mode):
        monkeypatch.setenv("PRIORMOTION_CONV_EPILOGUE", mode)
        eng = _engine(net.state_dict(), precision, "cuda", cuda_graph=False)
        with torch.inference_mode():
            return [[t.cpu() for t in eng.run_frame(b.cuda())] for b in bevs], "\n".join(eng.report())

    (ref, _), (got, rep) = frames("aten"), frames("default")
    assert "conv_epilogue" in rep, rep
    for fr, fg in zip(ref, got):
        for a, b in zip(fr, fg):
            assert torch.equal(a, b)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
@pytest.mark.parametrize("mode", ["1", "auto"])
def test_cuda_conv3x3_fused_route_matches_the_reference(net, precision, mode, monkeypatch):
    """PRIORMOTION_CONV3X3=1 (every 3x3 stride-1 conv conv3x3_fused's kernel takes) and =auto (the
    faster of it and cuDNN, timed per shape in CUDA graphs): frames within the table, graph and eager
    alike, and the report says where it ran (=1 always; =auto only if it won somewhere) and, under
    =auto, what it timed."""
    monkeypatch.setenv("PRIORMOTION_CONV3X3", mode)
    eng = _engine(net.state_dict(), precision, "cuda")
    _check_run_frame(net, eng, precision, "cuda")
    rep = "\n".join(eng.report())
    if mode == "1":
        assert "conv3x3_fused" in rep, rep
    else:  # every shape was timed, both routes in CUDA graphs as the frame runs them
        assert "us, cuDNN" in rep and "capture failed" not in rep, rep
    monkeypatch.setenv("PRIORMOTION_CONV3X3", "0")
    assert "conv3x3_fused" not in "\n".join(_engine(net.state_dict(), precision, "cuda").report())


@pytest.mark.parametrize("precision, dtype", [("fp32", torch.float32), ("bf16", torch.bfloat16)])
@pytest.mark.parametrize("mode", ["auto", "0", "1"])
def test_cpu_winograd_route_equals_the_python_plan_and_the_reference(net, precision, dtype, mode,
                                                                       monkeypatch):
    """$PRIORMOTION_CONV3X3_WINOGRAD: the 3x3 stride-1 layers the route takes run conv3x3_winograd
    (the report says which), the Python plan takes the same layers (bit for bit), and the frames
    stay within the table either way ("0": oneDNN's direct kernels only)."""
    if not supports_packing(torch.device("cpu"), dtype):
        pytest.skip(f"oneDNN lacks {dtype} here")
    monkeypatch.setenv("PRIORMOTION_CONV3X3_WINOGRAD", mode)
    eng = _engine(net.state_dict(), precision)
    rep = "\n".join(eng.report())
    route = _native._C.conv3x3_winograd_route
    small, big = route(dtype, 32, 32), route(dtype, 256, 256)  # conv1_2's channels, conv6_2's
    if mode == "0":
        assert not small and not big
    if mode == "auto" and dtype == torch.bfloat16:
        assert not small  # half types: only layers with >= 128 channels, and only without AMX
    winograd = [line for line in rep.splitlines() if line.startswith("conv3x3_winograd")]
    assert bool(winograd) == (small or big)
    if small:
        assert "conv1_2" in winograd[0]
    if big:
        assert "conv6_2" in winograd[0]
    bev = _bev(2)
    with torch.inference_mode():
        _, inc, cls, st = FrozenMotionNet(net, dtype, "cpu")(bev)
        got = eng.run(bev)
    assert all(torch.equal(a, b) for a, b in zip(got, (inc, cls, st)))
    _check_run_frame(net, eng, precision, "cpu")
