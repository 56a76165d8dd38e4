# SPDX-License-Identifier: Apache-2.0
"""The C++ engine's PriorMotion (csrc/engine/priormotion_engine.h): loads the file
ckpt.save_priormotion writes without Python, agrees with the float64 reference model and with
pm.Runtime (fp32 within 1e-4; bf16 within twice the reference model's own bf16 error), refuses bad
checkpoints and inputs naming the file, key or argument; CUDA cases (graph-captured frames) run where
a GPU is."""
import copy
import threading

import pytest
import torch

import priormotion_rt as pm
from priormotion_rt import _native
from priormotion_rt import checkpoint as ckpt
from priormotion_rt.frozen import supports_packing
from priormotion_rt.frozen.conv import widens
from priormotion_rt.models import MotionNet
from priormotion_rt.models.priormotion import build_priormotion

from conftest import (CPU_AVX2, CPU_AVX512, DEVICES, REPO, assert_frames_repeat, randomise_bn,
                      run_under_capability)

pytestmark = pytest.mark.skipif(
    not _native.available() or not hasattr(_native._C, "PriorMotionEngine")
    or not supports_packing(torch.device("cpu"), torch.float32),
    reason="extension without the C++ PriorMotion engine, or torch without oneDNN")

THRESHOLD = 0.2  # motion_postprocess's |d_20| threshold (metres)
FP32_ATOL = 1e-4
TF32_ATOL = 5e-2
LOW = {"bf16": torch.bfloat16, "fp16": torch.float16}


def _engine(*args, **kw):
    return _native._C.PriorMotionEngine(*args, **kw)


@pytest.fixture(scope="module")
def model():
    """build_priormotion(seed=3) with non-trivial BatchNorm statistics, and the small-init output
    layers scaled up so that motion, latent and refined logits matter (and the keep mask is not
    empty: |d_20| spans the 0.2 m threshold)."""
    m = build_priormotion(seed=3)
    randomise_bn(m, seed=1, bias=False)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        m.motion_pred.conv2.weight.mul_(30)
        m.dspg.fsd.conv2.weight.mul_(30)
        m.dspg.fsd.conv2.bias.normal_(0, 0.02, generator=g)
        m.dspg.latent_head.out.weight.mul_(100)
        m.dspg.refined_cell_classify.conv2.weight.mul_(30)
        m.dspg.refined_state_classify.conv2.weight.mul_(30)
    return m.eval()


@pytest.fixture(scope="module")
def path(model, tmp_path_factory):
    p = tmp_path_factory.mktemp("pm") / "priormotion.pth"
    ckpt.save_priormotion(p, model.config.to_dict(), model.state_dict(), init={"seed": 3})
    return str(p)


def _bev(b=1, h=64, w=64, seed=2):
    return torch.rand(b, 5, h, w, 13, generator=torch.Generator().manual_seed(seed)) < 0.08


_REF = {}


def _reference(model, bev, dtype=torch.float64, device="cpu"):
    """(displacement masked, keep, increments, class logits, state logits) of the plain reference
    model in `dtype` (float64: the truth), on the CPU as float64."""
    key = (id(model), bev.shape, int(bev.sum()), dtype, device)
    if key not in _REF:
        m = copy.deepcopy(model).to(device, dtype)
        with torch.inference_mode():
            out = m(bev.to(device))
            inc, cls, st = out.increments.float(), out.class_logits.float(), out.state_logits.float()
            disp, keep = pm.ops.motion_postprocess(inc, cls, st)
        _REF[key] = tuple(t.cpu().double() if t.is_floating_point() else t.cpu()
                          for t in (disp, keep, out.increments, out.class_logits, out.state_logits))
    return _REF[key]


def _near_decision(ref, tol):
    """Cells where the float64 reference is within `tol` of a keep-mask decision: |d_20| near the
    threshold, or a class (bg vs the best other) / state logit margin under tol."""
    _, _, inc, cls, st = ref
    d20 = inc.sum(1).norm(dim=1)  # |cumulative displacement at the last step|
    top2 = cls.topk(2, dim=1).values
    return ((d20 - THRESHOLD).abs() <= 20 * tol) | ((top2[:, 0] - top2[:, 1]) <= 2 * tol) | \
        ((st[:, 0] - st[:, 1]).abs() <= 2 * tol)


def _tolerances(model, bev, ref, precision, device):
    """Per output (increments, class logits, state logits): fp32 / tf32 fixed; fp16 / bf16 twice
    the reference model's own error in that precision plus a small floor."""
    if precision not in LOW:
        return (FP32_ATOL if precision == "fp32" else TF32_ATOL,) * 3
    low = _reference(model, bev, LOW[precision], device)
    return tuple(2 * (low[i] - ref[i]).abs().max().item() + 1e-3 for i in (2, 3, 4))


def _check_frame(frame, ref, tols, exact_mask):
    disp, keep, inc, cls, st = (t.cpu() for t in frame)
    assert disp.dtype == torch.float32 and keep.dtype == torch.bool
    for ours, i, name in ((inc, 2, "increments"), (cls, 3, "class logits"), (st, 4, "state logits")):
        err = (ours.double() - ref[i]).abs().max().item()
        assert err <= tols[i - 2], f"{name}: error {err} > {tols[i - 2]}"
    diff = keep != ref[1]
    if exact_mask:
        assert not diff.any()
    assert not (diff & ~_near_decision(ref, max(tols))).any(), "keep mask differs away from a threshold"
    both = (~diff)[:, None, None].expand_as(ref[0])
    assert (disp.double() - ref[0])[both].abs().max() <= 20 * tols[0]


def test_the_test_model_exercises_the_mask(model):
    ref = _reference(model, _bev(2))
    keep = ref[1]
    assert 0 < keep.sum() < keep.numel(), "the keep mask should be neither empty nor full"


@pytest.mark.parametrize("batch", [1, 2])
def test_fp32_matches_the_reference_and_the_runtime(model, path, batch):
    bev = _bev(batch, seed=batch)
    ref = _reference(model, bev)
    eng = _engine(path, "fp32")
    with torch.inference_mode():
        inc, cls, st = eng.run(bev)
        frame = eng.run_frame(bev)
        pred = pm.Runtime(path, precision="fp32").predict_bev(bev)
    assert inc.shape == (batch, 20, 2, 64, 64) and inc.dtype == torch.float32
    assert cls.shape == (batch, 5, 64, 64) and st.shape == (batch, 2, 64, 64)
    assert torch.equal(frame[2], inc) and torch.equal(frame[3], cls) and torch.equal(frame[4], st)
    _check_frame(frame, ref, (FP32_ATOL,) * 3, exact_mask=True)
    rt = (pred.displacement, pred.keep_mask, pred.increments, pred.category_logits, pred.state_logits)
    for a, b in zip(frame, rt):
        if a.is_floating_point():
            assert (a - b).abs().max() <= FP32_ATOL
        else:
            assert torch.equal(a, b)


@pytest.mark.parametrize("h, w", [(32, 64), (64, 32)])
def test_non_square_grids_and_dense_inputs(model, path, h, w):
    """Row/column arithmetic of the instance cells on H != W; uint8 counts and float grids take
    stage 1's dense first convolution."""
    bev = _bev(1, h, w, seed=h)
    ref = _reference(model, bev)
    eng = _engine(path)
    with torch.inference_mode():
        for grid in (bev, bev.to(torch.uint8) * 2, bev.float()):
            r = ref if grid.dtype == torch.bool else _reference(model, grid)
            _check_frame(eng.run_frame(grid), r, (FP32_ATOL,) * 3, exact_mask=False)


def test_other_config(tmp_path):
    """A config away from the defaults: more instances than pattern cells (padded, invalid),
    1x1 instance blocks, 4x4 windows (16x16 grids), ReLU candidate, equal branch widths (no static
    projection), one block each, other head counts."""
    from priormotion_rt.models.priormotion import PriorMotionConfig
    cfg = PriorMotionConfig(num_instances=80, instance_block=1, ssa_window=4, sgru_candidate="relu",
                            dynamic_channels=96, static_channels=96, dynamic_blocks=1,
                            static_blocks=1, tsa_heads=2, pca_heads=8, local_motion_channels=(4, 8),
                            prior_channels=64, hidden_channels=32)
    m = build_priormotion(seed=5, config=cfg).eval()
    with torch.no_grad():
        m.dspg.fsd.conv2.weight.mul_(30)
        m.dspg.latent_head.out.weight.mul_(100)
    p = tmp_path / "other.pth"
    ckpt.save_priormotion(p, cfg.to_dict(), m.state_dict())
    eng = _engine(str(p))
    assert eng.grid_multiple == 16
    bev = _bev(2, 16, 48, seed=7)
    ref = _reference(m, bev)
    with torch.inference_mode():
        _check_frame(eng.run_frame(bev), ref, (FP32_ATOL,) * 3, exact_mask=False)


def test_bf16_error_is_bounded_by_the_reference_models(model, path):
    if not supports_packing(torch.device("cpu"), torch.bfloat16):
        pytest.skip("oneDNN lacks bf16 here")
    bev = _bev(2, seed=4)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, "bf16", "cpu")
    eng = _engine(path, "bf16")
    with torch.inference_mode():
        inc, cls, st = eng.run(bev)
        frame = eng.run_frame(bev)
    assert inc.dtype == torch.bfloat16 and frame[2].dtype == torch.float32
    assert torch.equal(frame[2], inc.float())
    _check_frame(frame, ref, tols, exact_mask=False)


def test_bf16_widened_is_bounded_by_the_reference_models(model, path, monkeypatch):
    """The same bounds with every convolution and linear on oneDNN's float32 primitives, rounded
    to bf16 once (PRIORMOTION_ONEDNN_WIDEN=1; common/onednn.h): what a CPU without native bf16
    runs, here forced on one that has it. The report says which route ran."""
    monkeypatch.delenv("PRIORMOTION_ONEDNN_WIDEN", raising=False)
    if widens(torch.device("cpu"), torch.bfloat16):
        pytest.skip("widening is this CPU's default route: "
                    "test_bf16_error_is_bounded_by_the_reference_models runs it")
    monkeypatch.setenv("PRIORMOTION_ONEDNN_WIDEN", "1")
    bev = _bev(2, seed=4)
    ref = _reference(model, bev)
    eng = _engine(path, "bf16")
    assert "on widened BFloat16 operands" in "\n".join(eng.report())
    with torch.inference_mode():
        frame = eng.run_frame(bev)
    _check_frame(frame, ref, _tolerances(model, bev, ref, "bf16", "cpu"), exact_mask=False)


def test_state_dict_constructor_and_threads(model, path):
    bev = _bev(1, seed=6)
    a = _engine(path)
    b = _engine(model.config.to_dict(), model.state_dict())
    with torch.inference_mode():
        expected = a.run(bev)
        got = b.run(bev)
    assert all(torch.equal(x, y) for x, y in zip(expected, got))
    results = [None] * 3

    def work(i):
        with torch.inference_mode():
            results[i] = a.run_frame(bev)[2]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.equal(r, expected[0]) for r in results)


def test_bad_checkpoints_name_the_file_or_key(model, path, tmp_path):
    with pytest.raises(RuntimeError, match="cannot open the checkpoint file"):
        _engine(str(tmp_path / "missing.pth"))
    data = open(path, "rb").read()
    trunc = tmp_path / "truncated.pth"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(RuntimeError, match="truncated.pth"):
        _engine(str(trunc))
    cfg, sd = model.config.to_dict(), model.state_dict()

    def saved(name, config=cfg, state=sd, **kw):
        p = tmp_path / name
        ckpt.save_priormotion(p, config, state, **kw)
        return str(p)

    sd_missing = {k: v for k, v in sd.items() if k != "rvpe.tsa.qkv.weight"}
    p = saved("missing_key.pth", state=sd_missing)
    with pytest.raises(RuntimeError, match=r"missing_key.pth.*missing key 'rvpe.tsa.qkv.weight'"):
        _engine(p)
    sd_shape = dict(sd, **{"dspg.fsd.conv2.weight": torch.zeros(3, 32, 1, 1)})
    with pytest.raises(RuntimeError, match="'dspg.fsd.conv2.weight' must have shape"):
        _engine(saved("shape.pth", state=sd_shape))
    with pytest.raises(RuntimeError, match="missing key 'stpn.conv_pre_1.weight'"):
        _engine(saved("no_stage1.pth", state={k: v for k, v in sd.items() if not k.startswith("stpn.")}))
    with pytest.raises(RuntimeError, match="unexpected keys.*rvpe.extra"):
        _engine(saved("extra.pth", state=dict(sd, **{"rvpe.extra": torch.zeros(1)})))
    bad = dict(sd, **{"dspg.h0_conv.bias": torch.full((64,), float("nan"))})
    with pytest.raises(RuntimeError, match="non-finite values in: dspg.h0_conv.bias"):
        _engine(saved("nan.pth", state=bad))
    with pytest.raises(RuntimeError, match="unknown PriorMotion config keys: bogus"):
        _engine(saved("cfg.pth", config=dict(cfg, bogus=1)))
    with pytest.raises(RuntimeError, match="config key 'tsa_heads' must be an int"):
        _engine(saved("cfg2.pth", config=dict(cfg, tsa_heads="4")))
    with pytest.raises(RuntimeError, match="out_seq_len must be 20"):
        _engine(saved("cfg3.pth", config=dict(cfg, out_seq_len=10)))
    with pytest.raises(RuntimeError, match="kind 'priormotion'"):
        _engine(saved("kind.pth", kind="motionnet"))
    obj = torch.load(path, weights_only=True)
    obj["version"] = 2
    torch.save(obj, tmp_path / "v2.pth")
    with pytest.raises(RuntimeError, match="v2.pth: format version 2 is not supported"):
        _engine(str(tmp_path / "v2.pth"))
    mn = tmp_path / "motionnet.pth"
    torch.save({"model_state_dict": dict(MotionNet().state_dict())}, mn)
    with pytest.raises(RuntimeError, match="motionnet.pth: not a PriorMotion checkpoint.*MotionNetEngine"):
        _engine(str(mn))
    with pytest.raises(RuntimeError, match="precision must be"):
        _engine(path, "fp8")
    with pytest.raises(RuntimeError, match="unknown PriorMotion config keys: nope"):
        _engine(dict(cfg, nope=True), sd)


def test_bad_bev_names_the_argument(path):
    eng = _engine(path)
    with torch.inference_mode():
        with pytest.raises(RuntimeError, match=r"bev must be \(B, 5, H, W, 13\)"):
            eng.run(torch.zeros(1, 5, 64, 64, 12, dtype=torch.bool))
        with pytest.raises(RuntimeError, match="multiples of 32 for PriorMotion"):
            eng.run_frame(torch.zeros(1, 5, 48, 64, 13, dtype=torch.bool))
        with pytest.raises(RuntimeError, match="at least one sample"):
            eng.run(torch.zeros(0, 5, 64, 64, 13, dtype=torch.bool))
        with pytest.raises(RuntimeError, match="NaN or infinite"):
            eng.run_frame(torch.full((1, 5, 64, 64, 13), float("nan")))
        with pytest.raises(RuntimeError, match="bool, uint8 or floating"):
            eng.run(torch.zeros(1, 5, 64, 64, 13, dtype=torch.int32))


def test_report_says_what_runs_where(path, monkeypatch):
    rep = "\n".join(_engine(path).report())
    for part in ("PriorMotion engine on cpu", "stage 1: ", "window_attention_tsa", "sgru_rollout",
                 "fsd_tapsum_decode", "motion_postprocess", "oneDNN", "RVpE M0: "):
        assert part in rep
    monkeypatch.setenv("PRIORMOTION_M0_ATEN", "1")
    monkeypatch.setenv("PRIORMOTION_TSA_ATEN", "1")
    rep = "\n".join(_engine(path).report())
    assert "at::cumsum" in rep and "at::linear + add, at::mean" in rep


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "tf32", "bf16", "fp16"])
@pytest.mark.parametrize("cuda_graph", [True, False])
def test_run_frame_on_the_device(model, path, device, precision, cuda_graph):
    if device == "cpu" and (precision in ("tf32", "fp16") or not cuda_graph):
        pytest.skip("tf32 is CUDA only, fp16 has no fast CPU path, graphs are CUDA only")
    if device == "cpu" and precision == "bf16":
        pytest.skip("the CPU bf16 case is test_bf16_error_is_bounded_by_the_reference_models")
    bev = _bev(2, seed=9)
    ref = _reference(model, bev)
    eng = _engine(path, precision, device, cuda_graph=cuda_graph)
    tols = _tolerances(model, bev, ref, precision, device)
    for src in (bev, bev.to(device)):  # host input (pinned staging on CUDA) and device input
        with torch.inference_mode():
            frame = eng.run_frame(src)
            again = eng.run_frame(src)  # on CUDA the second call replays the captured graph
        assert frame[0].device.type == device
        assert all(torch.equal(a, b) for a, b in zip(frame, again))
        _check_frame(frame, ref, tols, exact_mask=precision == "fp32" and device == "cpu")
    rep = "\n".join(eng.report())
    assert ("CUDA graph captured" in rep) == (device == "cuda" and cuda_graph)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
@pytest.mark.parametrize("cuda_graph", [True, False])
def test_side_streams_change_no_bit(path, device, precision, cuda_graph, monkeypatch):
    """Side streams (CUDA, the default; $PRIORMOTION_SIDE_STREAMS=0 turns them off): RVpE's
    vector prior and local branch run on side streams beside the global branch, DSpG's FSD base,
    dynamic body, h0 and refined heads beside the rest (parallel branches of the captured graph),
    and stage 1's last decoders take their frame maxima from one. The frames equal the serial
    ones bit for bit, on a caller's stream too, and the report says so. The CPU ignores the
    setting (the same launch order)."""
    if device == "cpu" and (precision == "fp16" or not cuda_graph):
        pytest.skip("the CPU case checks only that the setting is ignored")
    bev = _bev(2, seed=13)
    monkeypatch.setenv("PRIORMOTION_SIDE_STREAMS", "0")
    serial = _engine(path, precision, device, cuda_graph=cuda_graph)
    monkeypatch.setenv("PRIORMOTION_SIDE_STREAMS", "1")
    side = _engine(path, precision, device, cuda_graph=cuda_graph)
    rep = "\n".join(side.report())
    assert ("RVpE branches:" in rep and "DSpG side streams:" in rep) == (device == "cuda")
    assert "side stream" not in "\n".join(serial.report())
    with torch.inference_mode():
        assert_frames_repeat(side, bev, serial.run_frame(bev), device)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_cuda_instance_inputs_change_no_bit(path, precision, monkeypatch):
    """The instances' LSTM inputs in one CUDA pass (engine/instance_inputs.h, the default) against
    ATen's ~20 ops ($PRIORMOTION_INSTANCE_INPUTS_ATEN=1): the same float32 operations in the same
    order (the means' too), so a graph-captured batch-2 frame is the same bit for bit; the report
    names the route."""
    bev = _bev(2, seed=39)
    (aten, rep_aten), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                        "PRIORMOTION_INSTANCE_INPUTS_ATEN", v)
                                      for v in "10")
    assert "LSTM inputs in one CUDA pass" in rep and "LSTM inputs in one CUDA pass" not in rep_aten
    for a, b in zip(aten, ours):
        assert torch.equal(a, b), (a.double() - b.double()).abs().max()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_instance_topk_changes_no_bit(path, device, precision, monkeypatch):
    """The instances' top-k by priormotion::stable_topk ($PRIORMOTION_TOPK_ATEN=0; CUDA's default)
    against ATen's stable sort of every cell ($PRIORMOTION_TOPK_ATEN=1; the CPU's default): the
    same cells, so the same frames bit for bit, on a LiDAR-like grid and on an empty one (every
    cell a tied zero-score peak: the first 64 cells by index); the report names the route, and
    each device's default is the route said."""
    if device == "cpu" and precision == "fp16":
        pytest.skip("fp16 engines are CUDA-only here")
    monkeypatch.delenv("PRIORMOTION_TOPK_ATEN", raising=False)
    assert ("stable_topk" in "\n".join(_engine(path, precision, device).report())) == (device == "cuda")
    for bev in (_bev(2, seed=36), torch.zeros(1, 5, 64, 64, 13, dtype=torch.bool)):
        monkeypatch.setenv("PRIORMOTION_TOPK_ATEN", "1")
        aten = _engine(path, precision, device)
        monkeypatch.setenv("PRIORMOTION_TOPK_ATEN", "0")
        ours = _engine(path, precision, device)
        assert "stable_topk" in "\n".join(ours.report())
        assert "stable_topk" not in "\n".join(aten.report())
        with torch.inference_mode():
            assert_frames_repeat(ours, bev, aten.run_frame(bev), device, runs=2)


@pytest.mark.cuda
def test_cuda_frame_runs_on_the_callers_stream(path):
    eng = _engine(path, "fp16", "cuda")
    bev = _bev(1).cuda()
    with torch.inference_mode():
        expected = eng.run_frame(bev)[2]
        s = torch.cuda.Stream()
        with torch.cuda.stream(s):
            out = eng.run_frame(bev, copy_outputs=False)[2].clone()
        s.synchronize()
    assert torch.equal(out, expected)


@pytest.mark.cuda
@pytest.mark.parametrize("tail", ["default", "no_motion_outputs", "clone"])
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_cuda_graph_fresh_outputs_are_written_by_motion_outputs(path, precision, tail, monkeypatch):
    """By default a PriorMotion CUDA frame ends with motion_outputs, whose captured launch writes a
    fresh frame's tensors itself (through the output table); with PRIORMOTION_MOTION_OUTPUTS=0
    (casts and motion_postprocess) or PRIORMOTION_GRAPH_OUTPUTS=clone they are clones. Either way
    every frame is fresh, equals the eager engine's frame of its input bit for bit, and a later
    replay leaves earlier frames alone. Captured on a third input, so an unwritten fresh tensor
    (holding the warm-up's values) cannot pass."""
    monkeypatch.delenv("PRIORMOTION_MOTION_OUTPUTS", raising=False)
    monkeypatch.delenv("PRIORMOTION_GRAPH_OUTPUTS", raising=False)
    eager = _engine(path, precision, "cuda", cuda_graph=False)
    if tail == "no_motion_outputs":
        monkeypatch.setenv("PRIORMOTION_MOTION_OUTPUTS", "0")
    elif tail == "clone":
        monkeypatch.setenv("PRIORMOTION_GRAPH_OUTPUTS", "clone")
    eng = _engine(path, precision, "cuda")
    a, b, c = (_bev(1, seed=s).cuda() for s in (21, 22, 23))
    with torch.inference_mode():
        want = [[t.clone() for t in eager.run_frame(x)] for x in (a, b)]
        eng.run_frame(c)                                   # captures
        fa, fb = eng.run_frame(a), eng.run_frame(b)
        fa2 = eng.run_frame(a)
        torch.cuda.synchronize()
    rep = "\n".join(eng.report())
    assert ("motion_outputs" in rep) == (tail != "no_motion_outputs"), rep
    assert ("fresh outputs written by its last kernel itself" in rep) == (tail == "default"), rep
    for frame, ref in ((fa, want[0]), (fb, want[1]), (fa2, want[0])):
        for got, exp in zip(frame, ref):
            assert got.dtype == exp.dtype and got.shape == exp.shape and torch.equal(got, exp)
    assert not torch.equal(want[0][2], want[1][2])
    ptrs = [{t.data_ptr() for t in f} for f in (fa, fb, fa2)]
    assert all(not (p & q) for i, p in enumerate(ptrs) for q in ptrs[i + 1:])


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_cuda_conv_epilogue_changes_no_bit(path, precision, monkeypatch):
    """PackedConv's one-pass bias/add/ReLU epilogue on CUDA (engine/conv_epilogue.h) in a whole
    PriorMotion frame (its non-ReLU convs: the heads' 1x1, the local fold with F_CS added, the
    DSpG projections and refined heads; in fp32 every conv) equals ATen's ops bit for bit
    (PRIORMOTION_CONV_EPILOGUE=aten)."""
    bev = _bev(2, seed=33)

    def frame(mode):
        monkeypatch.setenv("PRIORMOTION_CONV_EPILOGUE", mode)
        eng = _engine(path, precision, "cuda", cuda_graph=False)
        with torch.inference_mode():
            return [t.cpu() for t in eng.run_frame(bev)]

    for a, b in zip(frame("aten"), frame("default")):
        assert torch.equal(a, b)


def _cuda_frame_under(monkeypatch, path, precision, bev, var, value):
    """A fresh CUDA engine's graph-captured frame (outputs on the CPU) and report with $var=value
    at its construction: one side of a route A/B."""
    monkeypatch.setenv(var, value)
    eng = _engine(path, precision, "cuda")
    with torch.inference_mode():
        return [t.cpu() for t in eng.run_frame(bev)], "\n".join(eng.report())


def _assert_as_exact_as(ours, theirs, ref, tols):
    """ours within the tolerance table and, per output, within twice theirs' error of the float64
    reference plus half the table's floor."""
    _check_frame(ours, ref, tols, exact_mask=False)
    for i, tol in zip((2, 3, 4), tols):
        err_theirs, err = ((f[i].double() - ref[i]).abs().max().item() for f in (theirs, ours))
        assert err <= 2 * err_theirs + tol / 2, (i, err, err_theirs)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_cuda_conv_wgmma_route_is_as_exact_as_cudnn(model, path, precision, monkeypatch):
    """DSpG's 3x3 convs on the Hopper route ($PRIORMOTION_CONV_WGMMA=1, engine/conv3x3_wgmma.h:
    float32 sums rounded once) in a graph-captured batch-2 frame: within the tolerance table and
    within twice the cuDNN frame's error of the float64 reference; the report names the route.
    Skips where the route does not run (no sm_90 GPU, or a build without an sm_90a target)."""
    hook = getattr(_native._C, "_conv3x3_wgmma_cuda", None)
    probe = torch.zeros(1, 96, 8, 8, device="cuda", dtype=torch.half).contiguous(memory_format=torch.channels_last)
    if hook is None or hook(probe, torch.zeros(96, 96, 3, 3, device="cuda", dtype=torch.half), None, None,
                            False) is None:
        pytest.skip("the wgmma route does not run here (needs sm_90 and a build with an sm_90a target)")
    bev = _bev(2, seed=35)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, precision, "cuda")
    (cudnn, rep_cudnn), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                         "PRIORMOTION_CONV_WGMMA", v) for v in "01")
    assert "conv3x3_wgmma" in rep and "conv3x3_wgmma" not in rep_cudnn
    _assert_as_exact_as(ours, cudnn, ref, tols)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_cuda_fused_fsd_is_as_exact_as_the_split_one(model, path, precision, monkeypatch):
    """The FSD as one op (fsd_corner_decode's tensor-core kernel: no corners in memory; opt-in,
    $PRIORMOTION_FSD_FUSED=1) against the default corner conv + fsd_decode, in a graph-captured batch-2 frame: the
    logits (which the FSD does not touch) are equal bit for bit; the increments are at least as
    close to the float64 reference (within twice the split path's error: the fused corners are
    float32 sums, the split ones are rounded to the engine dtype); the report names the route."""
    bev = _bev(2, seed=34)
    ref = _reference(model, bev)

    (split, rep_split), (fused, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                          "PRIORMOTION_FSD_FUSED", v) for v in "01")
    assert "fsd_corner_decode" in rep and "fsd_corner_decode" not in rep_split
    for a, b in zip(split[3:], fused[3:]):
        assert torch.equal(a, b)
    err_split, err = ((f[2].double() - ref[2]).abs().max().item() for f in (split, fused))
    assert err <= 2 * err_split + 1e-6, (err, err_split)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
@pytest.mark.parametrize("batch", [1, 2])
def test_cuda_pipelined_fsd_equals_the_fused_one(path, precision, batch, monkeypatch):
    """The fused FSD launched beside the rollout ($PRIORMOTION_FSD_PIPELINED=1: each step's blocks
    wait on the rollout's step counter) gives the fused FSD's frames after the rollout
    ($PRIORMOTION_FSD_FUSED=1) bit for bit, graph-captured and eager; the report names the
    route. (Unset, the first variable changes nothing: checked by the other FSD tests.)"""
    bev = _bev(batch, seed=41)
    monkeypatch.setenv("PRIORMOTION_FSD_FUSED", "1")
    after, rep_after = _cuda_frame_under(monkeypatch, path, precision, bev, "PRIORMOTION_FSD_PIPELINED", "0")
    beside, rep = _cuda_frame_under(monkeypatch, path, precision, bev, "PRIORMOTION_FSD_PIPELINED", "1")
    assert "pipelined beside the rollout" in rep and "pipelined beside the rollout" not in rep_after
    for a, b in zip(after, beside):
        assert torch.equal(a, b)
    eng = _engine(path, precision, "cuda", cuda_graph=False)  # $PRIORMOTION_FSD_PIPELINED=1 still set
    with torch.inference_mode():
        for _ in range(2):
            for a, b in zip(after, eng.run_frame(bev)):
                assert torch.equal(a, b.cpu())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_fsd_tap_sums_are_as_exact_as_the_corners(model, path, device, precision, monkeypatch):
    """The FSD by tap sums (a 1x1 to 9*32 maps + fsd_tapsum_decode: the CPU's default,
    $PRIORMOTION_FSD_TAPSUM=1 on CUDA) against the corner conv + fsd_decode
    ($PRIORMOTION_FSD_TAPSUM=0; CUDA's default), batch 2 (graph-captured on CUDA): the logits
    (which the FSD does not touch) equal bit for bit; every output within the tolerance table and
    within twice the corner route's error of the float64 reference; the report names the route."""
    if device == "cpu" and precision == "fp16":
        pytest.skip("fp16 engines are CUDA-only here")
    bev = _bev(2, seed=37)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, precision, device)
    frames, reports = [], []
    for v in "01":
        monkeypatch.setenv("PRIORMOTION_FSD_TAPSUM", v)
        eng = _engine(path, precision, device)
        with torch.inference_mode():
            frames.append([t.cpu() for t in eng.run_frame(bev)])
        reports.append("\n".join(eng.report()))
    (corners, tapsum), (rep_corners, rep) = frames, reports
    assert "fsd_tapsum_decode" in rep and "fsd_tapsum_decode" not in rep_corners
    for a, b in zip(corners[3:], tapsum[3:]):
        assert torch.equal(a, b)
    _assert_as_exact_as(tapsum, corners, ref, tols)
    monkeypatch.delenv("PRIORMOTION_FSD_TAPSUM")
    default = "\n".join(_engine(path, precision, device).report())
    assert ("fsd_tapsum_decode" in default) == (device == "cpu")


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_cuda_attention_mlp_is_as_exact_as_atens_ops(model, path, precision, monkeypatch):
    """Each attention block's tail as one attention_mlp launch (the default on CUDA fp16/bf16)
    against the ATen ops it replaces ($PRIORMOTION_ATTENTION_MLP=0), in a graph-captured batch-2
    frame: every output within the tolerance table, and within twice the ATen route's error of
    the float64 reference (plus a floor of half the table's); the report names the route."""
    bev = _bev(2, seed=35)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, precision, "cuda")

    (aten, rep_aten), (fused, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                         "PRIORMOTION_ATTENTION_MLP", v) for v in "01")
    assert "attention_mlp" in rep and "attention_mlp" not in rep_aten
    _assert_as_exact_as(fused, aten, ref, tols)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_cuda_conv3x3_fused_route_is_as_exact_as_cudnn(model, path, precision, monkeypatch):
    """PRIORMOTION_CONV3X3=1: every fp16/bf16 3x3 stride-1 convolution that conv3x3_fused's kernel
    takes (STPN decoder, DSpG bodies) runs as that op instead of cuDNN, in a graph-captured batch-2
    frame: every output within the table and within twice cuDNN's route's error of the float64
    reference; the report names it."""
    bev = _bev(2, seed=36)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, precision, "cuda")
    (lib, rep_lib), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                      "PRIORMOTION_CONV3X3", v) for v in "01")
    assert "conv3x3_fused" in rep and "conv3x3_fused" not in rep_lib
    _assert_as_exact_as(ours, lib, ref, tols)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_cuda_sgru_terms_from_the_engine_are_as_exact_as_the_ops(model, path, precision,
                                                                 monkeypatch):
    """The rollout's step-invariant terms from the engine's one prepacked conv of Z0 (the default
    on CUDA: sgru_rollout_terms.h, the terms read in place as channel slices) against the op's own
    two convs and bias adds ($PRIORMOTION_SGRU_TERMS=op), in a graph-captured batch-2 frame:
    every output within the table and within twice the op route's error of the float64
    reference; the report names the route."""
    bev = _bev(2, seed=37)
    ref = _reference(model, bev)
    tols = _tolerances(model, bev, ref, precision, "cuda")
    (op, rep_op), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                    "PRIORMOTION_SGRU_TERMS", v)
                                  for v in ("op", "engine"))
    assert "from the engine's terms" in rep and "from the engine's terms" not in rep_op
    _assert_as_exact_as(ours, op, ref, tols)


def test_time_folded_local_motion_equals_the_conv3d_form(model, path, tmp_path, monkeypatch):
    """The local motion encoder's two forms (CUDA's time-folded 2-D convs with time-banded
    weights, the CPU's Conv3d) compute the same function; forced here on the CPU. The local branch
    matters in this comparison: zeroing its first conv moves the outputs by far more."""
    bev = _bev(2, seed=7)

    def run(p, form):
        monkeypatch.setenv("PRIORMOTION_LOCAL_MOTION_2D", form)
        with torch.inference_mode():
            return _engine(p, "fp32").run(bev)

    conv3d, folded = run(path, "0"), run(path, "1")
    sd = copy.deepcopy(model.state_dict())
    sd["rvpe.local_motion.conv3d_1.weight"].zero_()
    zeroed = tmp_path / "zeroed.pth"
    ckpt.save_priormotion(zeroed, model.config.to_dict(), sd, init={"seed": 3})
    moved = run(str(zeroed), "0")
    for a, b, z in zip(conv3d, folded, moved):
        diff, effect = (a - b).abs().max().item(), (a - z).abs().max().item()
        assert diff <= 1e-5 * max(1.0, a.abs().max().item()), diff
        assert effect > 100 * max(diff, 1e-7), (diff, effect)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_m0_pass_equals_atens_cumsum(model, path, monkeypatch, device, precision):
    """The engine's M0 in one pass (engine/cumulative_motion.h; CPU: float64 running sums as
    ATen's CPU cumsum, CUDA: float32 running sums as ATen's CUDA cumsum; float32 and engine-dtype
    outputs) gives the same bits as ATen's cumsum(inc, 1, float32) + cast (PRIORMOTION_M0_ATEN=1):
    every output of a batch-2 frame is equal, and the report says which ran. M0 feeds the local
    motion branch and the TSA tokens, so a wrong M0 moves every output."""
    if device == "cpu" and precision == "fp16":
        pytest.skip("fp16 has no fast CPU path")
    if device == "cpu" and not (CPU_AVX512 or CPU_AVX2):
        pytest.skip("the CPU pass needs AVX512-F/BW/VL or AVX2; without them both settings run ATen's")
    bev = _bev(2, h=64, w=96, seed=8)

    def frame(aten):
        monkeypatch.setenv("PRIORMOTION_M0_ATEN", aten)
        eng = _engine(path, precision, device)
        with torch.inference_mode():
            out = [t.cpu() for t in eng.run_frame(bev)]
        return out, "\n".join(eng.report())

    (ref, rep_aten), (got, rep) = frame("1"), frame("0")
    assert "at::cumsum" in rep_aten and ("one CUDA pass" if device == "cuda" else "one CPU pass") in rep
    for a, b in zip(ref, got):
        assert torch.equal(a, b)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_cuda_tsa_tokens_pass_is_as_exact_as_atens_ops(model, path, precision, monkeypatch):
    """The CUDA engine's token embedding + TSA's first LayerNorm in one pass
    (engine/tsa_tokens_cuda.cu; CUDA's default since session 32, PRIORMOTION_TSA_ATEN=0 here)
    against ATen's linear + add + layer_norm_rows (PRIORMOTION_TSA_ATEN=1):
    fp32 frames agree to round-off; fp16/bf16 frames within the table and within twice the ATen
    route's error of float64 (plus half the table's floor); the report names the route."""
    bev = _bev(2, seed=37)
    ref = _reference(model, bev)

    (aten, rep_aten), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                        "PRIORMOTION_TSA_ATEN", v) for v in "10")
    route = "tokens + TSA's first LayerNorm in one CUDA pass"
    assert route in rep and route not in rep_aten
    if precision == "fp32":
        for a, b in zip(aten[2:], ours[2:]):
            assert (a - b).abs().max() <= 1e-5 * a.abs().max(), (a - b).abs().max()
        return
    _assert_as_exact_as(ours, aten, ref, _tolerances(model, bev, ref, precision, "cuda"))


@pytest.mark.skipif(not CPU_AVX512 or not CPU_AVX2,
                    reason="on a CPU without AVX-512 the default run already takes the AVX2 passes")
def test_cpu_engine_passes_in_avx2_on_an_avx512_cpu():
    """The engine's own CPU passes (M0, the TSA tokens and mean) in their AVX2 width, which an
    AVX-512 CPU reaches only with ATEN_CPU_CAPABILITY=avx2 (a fresh process)."""
    run_under_capability("avx2", f"""
        import pytest
        rc = pytest.main(["-q", "-p", "no:cacheprovider", {str(REPO / "tests" / "test_engine_priormotion.py")!r},
                          "-k", "tsa_passes_agree or (m0_pass and cpu)"])
        assert rc == 0, rc
        print("ok")
    """, timeout=300)


def test_cpu_tsa_passes_agree_with_atens_ops(model, path, monkeypatch):
    """The CPU engine's token embedding and mean over time (engine/tsa_tokens.h: one pass each,
    float32 math rounded once) against ATen's linear + add and mean (PRIORMOTION_TSA_ATEN=1): fp32
    frames agree to round-off; bf16 frames stay as close to float64 as ATen's route is (the bound
    of the bf16 test: twice its error plus a floor)."""
    bev = _bev(2, h=64, w=96, seed=9)

    def frame(aten, precision):
        monkeypatch.setenv("PRIORMOTION_TSA_ATEN", aten)
        eng = _engine(path, precision)
        # The report says which route ran (on a CPU without AVX-512 or AVX2 both are ATen's).
        fused = "TSA mean over time: one vector pass each" in "\n".join(eng.report())
        assert fused == (aten == "0" and (CPU_AVX512 or CPU_AVX2))
        with torch.inference_mode():
            return eng.run_frame(bev)

    for a, b in zip(frame("1", "fp32")[2:], frame("0", "fp32")[2:]):
        assert (a - b).abs().max() <= 1e-6 * a.abs().max(), (a - b).abs().max()
    if not supports_packing(torch.device("cpu"), torch.bfloat16):
        return
    ref = _reference(model, bev)
    for a, b, r in zip(frame("1", "bf16")[2:], frame("0", "bf16")[2:], ref[2:]):
        err_aten, err = ((x.double() - r).abs().max().item() for x in (a, b))
        assert err <= 2 * err_aten + 1e-6, (err, err_aten)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_cuda_scheduling_switches_change_no_bit(path, precision, monkeypatch):
    """Per-node graph priorities (the default: the critical streams high, the graph instantiated
    with its nodes' priorities; $PRIORMOTION_GRAPH_PRIORITY=0 turns them off) reorder independent
    launches only, and DSpG's two bodies' inputs in one CUDA pass (the default) equal ATen's
    broadcasts ($PRIORMOTION_DSPG_SPLIT_ATEN=1). Every graph-captured batch-2 frame (replayed
    twice, on a caller's stream) equals the default engine's bit for bit, and the report names
    each setting."""
    for var in ("PRIORMOTION_GRAPH_PRIORITY", "PRIORMOTION_DSPG_SPLIT_ATEN"):
        monkeypatch.delenv(var, raising=False)
    bev = _bev(2, seed=41)
    base = _engine(path, precision, "cuda")
    with torch.inference_mode():
        want = [t.clone() for t in base.run_frame(bev.cuda())]
    rep = "\n".join(base.report())
    assert "DSpG split: prior * P and prior * (1 - P) in one CUDA pass" in rep
    assert "per-node stream priorities" in rep
    for var, value, gone in (("PRIORMOTION_GRAPH_PRIORITY", "0", "per-node stream priorities"),
                             ("PRIORMOTION_DSPG_SPLIT_ATEN", "1", "DSpG split")):
        monkeypatch.setenv(var, value)
        eng = _engine(path, precision, "cuda")
        with torch.inference_mode():
            assert_frames_repeat(eng, bev, want, "cuda", runs=2)
        assert gone not in "\n".join(eng.report()), (var, value)
        monkeypatch.delenv(var)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_cuda_pooled_token_pass_changes_no_bit(path, precision, monkeypatch):
    """The global branch's token pass pooling M0's 4 x 4 windows itself (the default) against ATen's
    avg_pool2d and the permuted copy before the same pass ($PRIORMOTION_TSA_POOL_ATEN=1): ATen's
    pooled values, so the graph-captured batch-2 frames are the same bit for bit; the report
    names the route."""
    bev = _bev(2, seed=43)
    (aten, rep_aten), (ours, rep) = (_cuda_frame_under(monkeypatch, path, precision, bev,
                                                        "PRIORMOTION_TSA_POOL_ATEN", v) for v in "10")
    said = "M0's 4 x 4 pool in the same pass"
    assert said in rep and said not in rep_aten
    for a, b in zip(aten, ours):
        assert torch.equal(a, b), (a.double() - b.double()).abs().max()


@pytest.mark.parametrize("device", DEVICES)
def test_static_body_padding_is_the_same_function(model, path, device, monkeypatch):
    """$PRIORMOTION_DSPG_STATIC_PAD=128: DSpG's 96-channel static body carried at 128 channels, the
    extra ones zero (zero weights and biases, read by the projection with zero weights). The same
    function: fp32 frames agree with the unpadded engine's to round-off (the libraries may sum in
    another order) and with the float64 reference within the table; the report says so. A width
    below the checkpoint's is ignored."""
    bev = _bev(2, seed=45)
    ref = _reference(model, bev)
    monkeypatch.delenv("PRIORMOTION_DSPG_STATIC_PAD", raising=False)
    plain = _engine(path, "fp32", device)
    monkeypatch.setenv("PRIORMOTION_DSPG_STATIC_PAD", "128")
    padded = _engine(path, "fp32", device)
    monkeypatch.setenv("PRIORMOTION_DSPG_STATIC_PAD", "64")
    narrow = _engine(path, "fp32", device)
    said = "DSpG static body carried at 128 channels (96 of the checkpoint, the rest zero)"
    assert said in "\n".join(padded.report())
    assert "static body carried" not in "\n".join(plain.report()) + "\n".join(narrow.report())
    with torch.inference_mode():
        fp, fq = plain.run_frame(bev), padded.run_frame(bev)
    for x, y in zip(fp[2:], fq[2:]):
        assert (x.cpu() - y.cpu()).abs().max() <= 1e-5 * max(1.0, x.abs().max().item())
    _check_frame([t.cpu() for t in fq], ref, (FP32_ATOL,) * 3, exact_mask=False)
