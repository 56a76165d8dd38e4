# SPDX-License-Identifier: Apache-2.0
"""bench/bench_e2e.py (issue 6's end-to-end frame benchmark): a tiny CPU run through
`priormotion-rt bench --e2e` (MotionNet, batch 1, 2 frames, no compile) checked against the JSON
contract; the impl names, the goal checks on synthetic CUDA rows, fail-soft rows, --report."""
import json

import pytest
import torch

from priormotion_rt.benchmark import load_bench
from priormotion_rt.cli import main as cli

E2E = load_bench("bench_e2e")
KEYS = {"name", "impl", "device", "dtype", "batch", "median_ms", "p90_ms", "p99_ms", "throughput",
        "peak_mem_mb", "frames"}


def test_cpu_run_json_schema(tmp_path, capsys):
    path, md = tmp_path / "e2e.json", tmp_path / "cpu.md"
    assert cli(["bench", "--e2e", "--models", "motionnet", "--batches", "1", "--frames", "2",
                "--warmup", "0", "--no-compile", "--impls", "ours_bf16,torch_eager_bf16",
                "--threads", "2", "--json", str(path), "--markdown", str(md)]) == 0
    recs = json.loads(path.read_text())
    assert recs[0]["name"] == "environment" and {"torch", "git"} <= set(recs[0]["env"])
    rows = recs[1:]
    frames = {r["impl"]: r for r in rows if "stage" not in r}
    assert set(frames) == {"ours_bf16", "torch_eager_bf16"}
    for r in rows:
        assert KEYS <= set(r), KEYS - set(r)
        assert r["name"] == "frame.motionnet" and r["device"] == "cpu" and r["batch"] == 1
        assert r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"] and r["frames"] == 2
        assert r["peak_mem_mb"] is None  # CPU
    ours = frames["ours_bf16"]
    assert ours["dtype"] == "bf16" and ours["throughput"] == pytest.approx(1e3 / ours["median_ms"])
    assert {r["stage"] for r in rows if "stage" in r} == {"voxelize", "model", "postprocess"}
    for r in frames.values():  # correctness against the fp32 eager reference
        assert r["cells"] == 256 * 256 and r["keep_mismatch"] >= 0
        assert 0 <= r["max_abs_motion_diff"] < 1.0
    out = capsys.readouterr().out
    assert "speed-up" in out and "torch_eager_bf16" in out and "correctness" in out
    assert md.read_text().startswith("\n## Whole frames end to end")
    torch.set_num_threads(2)


def test_impl_names_contract():
    cuda = {(i.impl, i.dtype) for i in E2E.default_impls("cuda")}
    assert cuda == {("ours_fp32", "fp32"), ("ours_tf32", "tf32"), ("ours_fp16", "fp16"),
                    ("ours_bf16", "bf16"), ("torch_eager_fp32", "fp32"), ("torch_eager_fp16", "fp16"),
                    ("torch_compile", "fp16"), ("torch_compile_nocudagraphs", "fp16")}
    cpu = {(i.impl, i.dtype) for i in E2E.default_impls("cpu")}
    assert cpu == {("ours_fp32", "fp32"), ("ours_bf16", "bf16"), ("torch_eager_fp32", "fp32"),
                   ("torch_compile", "fp32"), ("torch_compile", "bf16")}
    sel = E2E.select_impls(E2E.default_impls("cuda"), "ours_fp16,compile,torch_eager_fp32", "cuda")
    assert [i.impl for i in sel] == ["ours_fp16", "torch_compile", "torch_compile_nocudagraphs",
                                     "torch_eager_fp32"]
    with pytest.raises(ValueError, match="unknown"):
        E2E.select_impls(E2E.default_impls("cpu"), "ours_fp64", "cpu")
    with pytest.raises(ValueError, match="CUDA"):
        E2E.select_impls(E2E.default_impls("cpu"), "torch_compile_nocudagraphs", "cpu")


def _row(name, impl, dtype, ms, device="cuda", batch=1, **kw):
    return {"name": f"frame.{name}", "impl": impl, "device": device, "dtype": dtype, "batch": batch,
            "median_ms": ms, "p90_ms": ms, "p99_ms": ms, "throughput": ms and batch / ms * 1e3,
            "peak_mem_mb": 10.0, "frames": 200, **kw}


def test_goal_checks_cuda_and_cpu():
    rows = [_row("motionnet", "ours_fp16", "fp16", 0.8), _row("motionnet", "torch_compile", "fp16", 3.0),
            _row("motionnet", "torch_compile", "fp32", 1.0), _row("motionnet", "torch_eager_fp32", "fp32", 7.0),
            _row("priormotion", "ours_fp16", "fp16", 3.5),
            _row("priormotion", "torch_compile", "fp16", None, error="CompileTimeout: ...")]
    lines = "\n".join(E2E.goal_lines(rows))
    assert "frame.motionnet b1 ours_fp16 <= 1.0 ms: 0.800 ms, met" in lines
    assert "frame.motionnet b1 ours_fp16 >= 3x torch_compile(fp16): 3.75x, met" in lines  # not the fp32 row
    assert "frame.motionnet b1 ours_fp16 >= 10x torch_eager_fp32: 8.75x, NOT met" in lines
    assert "frame.priormotion b1 ours_fp16 <= 3.0 ms: 3.500 ms, NOT met" in lines
    assert "frame.priormotion b1 ours_fp16 >= 3x torch_compile: not measured" in lines
    cpu = [_row("motionnet", "ours_fp32", "fp32", 50, "cpu"), _row("motionnet", "torch_compile", "fp32", 60, "cpu"),
           _row("motionnet", "ours_bf16", "bf16", 30, "cpu", 8), _row("motionnet", "torch_compile", "bf16", 20, "cpu", 8)]
    lines = "\n".join(E2E.goal_lines(cpu))
    assert "frame.motionnet b1 ours_fp32 faster than torch_compile (fp32, freezing): 1.20x, met" in lines
    assert "frame.motionnet b8 ours_bf16 faster than torch_compile (bf16, freezing): 0.67x, NOT met" in lines
    # rows merged from several calls (--report): pairs from one run first, else marked as mixed
    runs = [_row("motionnet", "ours_fp16", "fp16", 1.0, run="a"), _row("motionnet", "torch_eager_fp32", "fp32", 20.0, run="a"),
            _row("motionnet", "ours_fp16", "fp16", 0.5, run="b"), _row("motionnet", "torch_compile", "fp16", 2.0, run="b"),
            _row("motionnet", "torch_eager_fp32", "fp32", 4.0, run="c")]
    lines = "\n".join(E2E.goal_lines(runs))
    assert "torch_compile(fp16): 4.00x, met" in lines and "torch_eager_fp32: 20.00x, met" in lines
    assert "different runs" not in lines
    assert E2E.ratio_lines(runs) == ["frame.motionnet b1 ours_fp16 (1.000 ms) is 20.00x torch_eager_fp32",
                                     "frame.motionnet b1 ours_fp16 (0.500 ms) is 4.00x torch_compile(fp16)"]
    mixed = "\n".join(E2E.goal_lines(runs[2:]))
    assert "torch_eager_fp32: 8.00x, NOT met (ours and the baseline from different runs)" in mixed
    ratios = "\n".join(E2E.ratio_lines(rows))
    assert "3.75x torch_compile(fp16)" in ratios and "8.75x torch_eager_fp32" in ratios
    table = E2E.format_table(rows)
    assert "ERROR: CompileTimeout" in table and E2E.markdown(rows, {"git": "x"}, "cmd").count("| motionnet") == 4


def test_fail_soft_and_report(tmp_path, capsys, monkeypatch):
    def boom(spec, *a, **k):
        if spec.impl == "ours_bf16":
            raise RuntimeError("no kernel for this\nsecond line")
        return (lambda: None), {}
    monkeypatch.setattr(E2E, "build", boom)
    monkeypatch.setattr(E2E, "reference_outputs", lambda *a: (_ for _ in ()).throw(RuntimeError("x")))
    specs = [E2E.Impl("ours_bf16", "bf16", "ours"), E2E.Impl("torch_eager_fp32", "fp32", "eager")]
    rows = E2E.run_group("motionnet", 1, specs, None, [[]], torch.device("cpu"), 2, 0, None, False)
    by = {r["impl"]: r for r in rows}
    assert by["ours_bf16"]["error"] == "RuntimeError: no kernel for this" and by["ours_bf16"]["median_ms"] is None
    assert by["torch_eager_fp32"]["frames"] == 2 and "error" not in by["torch_eager_fp32"]
    path = tmp_path / "r.json"
    path.write_text(json.dumps([{"name": "environment", "env": {"git": "abc"}}] + rows))
    assert E2E.main(["--report", str(path)]) == 0
    out = capsys.readouterr().out
    assert "git=abc" in out and "ERROR: RuntimeError: no kernel" in out


def test_cuda_branch_control_flow(monkeypatch):
    """The CUDA branch of run_group on the CPU, torch.cuda's calls stubbed: warm-up and timed frame
    counts, ours' checked frame after two decoy frames, peak memory read once per impl, the
    profile pass of a Runtime with `profile`, and an impl that raises in the middle (the others
    still run)."""
    calls = {"sync": 0, "reset": 0, "frames": {}}
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a: calls.__setitem__("sync", calls["sync"] + 1))
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats",
                        lambda *a: calls.__setitem__("reset", calls["reset"] + 1))
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda *a: 3 * 2**20)
    monkeypatch.setattr(torch.cuda, "empty_cache", lambda: None)
    ref = (torch.zeros(1, 20, 2, 4, 4), torch.zeros(1, 4, 4, dtype=torch.bool), torch.zeros(1, 20, 2, 4, 4),
           torch.zeros(1, 5, 4, 4), torch.zeros(1, 2, 4, 4))  # displacement, keep, increments, logits
    monkeypatch.setattr(E2E, "reference_outputs", lambda *a: ref)

    class Pred:
        def __init__(self, profile):
            self.displacement, self.keep_mask, self.increments = ref[0], ref[1], ref[2]
            self.category_logits, self.state_logits = ref[3], ref[4]
            self.timings_ms = {"voxelize": 1.0, "model": 5.0 if profile else 0.1, "postprocess": 1.0}

    class RT:
        profile, cuda_graph, graph_log = False, True, ["captured (1, 5, 4, 4, 13)"]

    def fake_build(spec, *a, **k):
        n = calls["frames"].setdefault(spec.impl, [0])
        if spec.impl == "torch_eager_fp16":
            def bad():
                n[0] += 1
                if n[0] > 3:
                    raise RuntimeError("CUDA error: an illegal memory access")
                return ref
            return bad, {}
        rt = RT()

        def fn():
            n[0] += 1
            return Pred(rt.profile) if spec.kind == "ours" else ref
        fn.runtime = rt if spec.kind == "ours" else None
        if spec.kind == "ours":
            d = calls["frames"].setdefault("decoy", [0])
            fn.decoy = lambda: d.__setitem__(0, d[0] + 1)
        return fn, {}
    monkeypatch.setattr(E2E, "build", fake_build)
    specs = [E2E.Impl("ours_fp16", "fp16", "ours"), E2E.Impl("torch_eager_fp16", "fp16", "eager"),
             E2E.Impl("torch_eager_fp32", "fp32", "eager")]
    rows = E2E.run_group("motionnet", 1, specs, None, [[]], torch.device("cuda"), 7, 10, None, False)
    frames = {r["impl"]: r for r in rows if "stage" not in r}
    assert frames["ours_fp16"]["frames"] == 7 and frames["ours_fp16"]["peak_mem_mb"] == 3.0
    # warm-up, the checked frame after the decoys, timed, profile warm-up + pass
    assert calls["frames"]["ours_fp16"][0] == 10 + 1 + 7 + 2 + 7
    assert calls["frames"]["decoy"][0] == 2
    stages = {r["stage"]: r for r in rows if "stage" in r}
    assert stages["model"]["median_ms"] == 5.0 and stages["model"]["frames"] == 7  # the profile pass
    assert frames["ours_fp16"]["graph_log"] == ["captured (1, 5, 4, 4, 13)"]
    assert "profile" in frames["ours_fp16"]["stage_timing"]
    assert frames["torch_eager_fp16"]["error"].startswith("RuntimeError: CUDA error")
    assert frames["torch_eager_fp32"]["frames"] == 7 and frames["torch_eager_fp32"]["keep_mismatch"] == 0
    assert calls["reset"] == 3  # reset_peak_memory_stats once per impl
