# SPDX-License-Identifier: Apache-2.0
"""The device-independent pieces of the kernel benchmark: timing harness (CPU path), summary
stats, byte/FLOP counts, roofline floor, records, goals, tables and the markdown writer; and the
`bench --suite --only bench_kernels` wiring on one small case."""
import json

import pytest
import torch

from priormotion_rt import kernel_report as KR
from priormotion_rt.benchmark import summarize
from priormotion_rt.cli import main as cli
from priormotion_rt.gpu_timing import Flusher, capture_graph, measure

H100 = KR.peaks_for("NVIDIA H100 80GB HBM3")


def test_summarize():
    s = summarize([float(i) for i in range(1, 101)])
    assert s["median_ms"] == 50.5 and s["runs"] == 100 and s["min_ms"] == 1.0
    assert s["p90_ms"] == pytest.approx(90.1)


def test_measure_cpu_warm_and_cold():
    calls = []
    fn = lambda: calls.append(1)  # noqa: E731
    warm = measure(fn, "cpu", repeats=7, warmup=3)
    cold = measure(fn, "cpu", repeats=5, warmup=0, l2="cold",
                   flusher=Flusher(torch.device("cpu"), 1 << 16))
    assert len(warm) == 7 and len(cold) == 5 and len(calls) == 15
    assert all(t >= 0 for t in warm + cold)
    with pytest.raises(ValueError, match="l2 must be"):
        measure(fn, "cpu", l2="hot")
    with pytest.raises(RuntimeError, match="CUDA graphs need"):
        capture_graph(fn, torch.device("cpu"))


def test_peaks_table():
    assert H100["match"] == "H100" and H100["gbps"] == 3350.0
    assert KR.peaks_for("NVIDIA H200")["gbps"] == 4800.0
    assert KR.peaks_for("NVIDIA H100 PCIe")["match"] == "H100 PCIe"
    assert KR.peaks_for(None) is None and KR.peaks_for("Intel(R) Xeon(R)") is None


def test_costs_at_design_shapes():
    # voxel scatter: 5 sweeps -> (5, 13, 256, 256) fp16, zero-fill included
    assert KR.voxel_scatter_cost(139912, 5 * 13 * 256 * 256, 2) == (139912 * 12 + 4259840 * 2, 0)
    # voxel cells: the same points read, one int32 / int64 offset each written
    assert KR.voxel_cells_cost(139912, KR.ELEM["int32"]) == (139912 * 16, 0)
    assert KR.voxel_cells_cost(139912, KR.ELEM["int64"]) == (139912 * 20, 0)
    # TSA: 4096 sequences of 20 tokens, C = 64, bf16
    nbytes, flops = KR.attention_cost(4096 * 20 * 20, 64, 4096 * 20 * 192, 4096 * 20 * 64, 2)
    assert flops == 4 * 4096 * 400 * 64 and nbytes == 4096 * 20 * 256 * 2
    # SGRU step: the 906 MFLOP of bench_sgru_step (two 3x3 convs, hid 64, 64 x 64)
    assert KR.sgru_step_cost(1, 64, 64, 64, 4)[1] == 905_969_664
    rb, rf = KR.sgru_rollout_cost(1, 64, 32, 64, 64, 20, 2)
    assert rf == 20 * 905_969_664 + 2 * 4096 * 9 * 32 * 192 and rb > 20 * 4096 * 64 * 2
    assert KR.motion_postprocess_cost(1, 20, 5, 256, 256, 4)[0] == 65536 * (47 * 4 + 160 + 1)
    # FSD corner GEMM + decode: 20 steps of 65^2 anchors x 512 x 256, no corners in the bytes
    fb, ff = KR.fsd_corner_decode_cost(1, 20, 64, 32, 2, 64, 64, 4, 2)
    assert ff == 20 * (2 * 65 * 65 * 512 * 256 + 65536 * 2 * 32 * 3)
    assert fb == (20 * 64 * 4096 + 512 * 256 + 32 * 65536 + 20 * 2 * 65536) * 2
    # FSD by tap sums: 20 steps of a 64 -> 288 1x1 at 64^2, the sums written and read back once
    tb, tf = KR.fsd_tapsum_decode_cost(1, 20, 64, 32, 2, 64, 64, 4, 2)
    assert tf == 20 * (2 * 4096 * 288 * 64 + 65536 * 2 * 32 * 3)
    assert tb == (20 * (64 * 4096 + 2 * 288 * 4096) + 288 * 64 + 32 * 65536 + 20 * 2 * 65536) * 2
    assert ff / tf > 5  # the corner GEMM + decode against the 1x1 + decode: 6.8x


def test_case_dtypes():
    """voxel_cells' dtype is its index dtype: the requested int32 / int64, else both; the float
    cases never get an index dtype."""
    from priormotion_rt.benchmark import load_bench
    K = load_bench("kernel_cases")
    assert K.case_dtypes("voxel_cells", ("fp16", "bf16", "fp32")) == ("int32", "int64")
    assert K.case_dtypes("voxel_cells", ("fp32", "int32")) == ("int32",)
    assert K.case_dtypes("voxel_scatter", ("fp32", "int32")) == ("fp32",)
    assert K.case_dtypes("lstm_final_state", ("fp16", "bf16")) == ()
    assert K.impl_names("voxel_cells") == ("ours", "torch_eager", "torch_compile")
    assert "voxel_cells" in K.CASES and K.NAMES["voxel_cells"] == "voxel_cells"


def test_attention_mlp_cases():
    """attention_mlp's benchmark: one record name (the op's) over PriorMotion's TSA and Swin
    shapes, both selected by `--ops attention_mlp`; x + attn read, out written, the weights read
    once; 2 flops a multiply-add of the three GEMMs."""
    from priormotion_rt.benchmark import load_bench
    K = load_bench("kernel_cases")
    B = load_bench("bench_kernels")
    keys = ("attention_mlp_tsa", "attention_mlp_swin")
    assert all(K.NAMES[k] == "attention_mlp" for k in keys)
    assert B.select("attention_mlp") == list(keys)
    assert K.impl_names("attention_mlp_tsa") == ("ours", "torch_eager", "torch_compile")
    assert K.ATTENTION_MLP_SHAPES["attention_mlp_tsa"][1:] == (81920, 64, 128)
    assert K.ATTENTION_MLP_SHAPES["attention_mlp_swin"][1:] == (4096, 64, 256)
    weights = 64 * 64 + 64 + 2 * 64 + 2 * 128 * 64 + 128 + 64
    assert K.attention_mlp_cost(81920, 64, 128, 2) == ((3 * 81920 * 64 + weights) * 2,
                                                       2 * 81920 * (64 * 64 + 2 * 64 * 128))
    assert K.attention_mlp_cost(4096, 64, 256, 4)[1] == 2 * 4096 * (64 * 64 + 2 * 64 * 256)


def test_stable_topk_cases():
    """stable_topk's benchmark: one record name (the op's) over PriorMotion's instance selection at
    batch 1 and 8, both selected by `--ops stable_topk`, float32 only; x read, values (float32) and
    indices (int64) written, no FLOPs. The eager baseline (the engine's stable sort of -x on the
    device) is the reference's order on the case's own keys."""
    from priormotion_rt.benchmark import load_bench
    from priormotion_rt.ops import stable_topk_reference
    K = load_bench("kernel_cases")
    B = load_bench("bench_kernels")
    keys = ("stable_topk_b1", "stable_topk_b8")
    assert all(K.NAMES[k] == "stable_topk" for k in keys)
    assert B.select("stable_topk") == list(keys)
    assert K.impl_names("stable_topk_b1") == ("ours", "torch_eager", "torch_compile")
    assert K.STABLE_TOPK_SHAPES == {"stable_topk_b1": (1, 4096, 64),
                                    "stable_topk_b8": (8, 4096, 64)}
    assert K.case_dtypes("stable_topk_b8", ("fp16", "bf16", "fp32")) == ("fp32",)
    assert K.case_dtypes("stable_topk_b1", ("fp16", "bf16")) == ()
    assert K.stable_topk_cost(8, 4096, 64) == (8 * 4096 * 4 + 8 * 64 * (4 + 8), 0)
    case = K.build("stable_topk_b8", "fp32", torch.device("cpu"))
    assert case.name == "stable_topk" and case.tol == 0.0
    assert (case.nbytes, case.flops) == K.stable_topk_cost(8, 4096, 64)
    fn, (x, k) = case.ref
    assert x.shape == (8, 4096) and x.dtype == torch.float32 and k == 64
    assert (x == -1).sum() > 8 * 4096 // 2  # mostly non-peak cells: ties at -1
    values, indices = fn(x, k)
    want = stable_topk_reference(x, k)
    assert torch.equal(indices, want[1]) and torch.equal(values, want[0])
    with pytest.raises(K.Unavailable, match="float32 only"):
        K.build("stable_topk_b1", "fp16", torch.device("cpu"))


def test_floor():
    assert KR.floor_ms(3_350_000, 0, "fp16", H100) == (pytest.approx(1e-3), "memory")
    assert KR.floor_ms(1000, 989 * 10 ** 9, "bf16", H100) == (pytest.approx(1.0), "compute")
    assert KR.floor_ms(1000, 67 * 10 ** 9, "fp32", H100)[0] == pytest.approx(1.0)
    assert KR.floor_ms(1000, 10, "fp16", None) == (None, "")


def _rows(ours_ms, eager_ms, compile_ms, name="voxel_scatter", device="cuda"):
    def mk(impl, ms):
        return KR.record(name, impl, device, "fp16", {"median_ms": ms, "p90_ms": ms, "runs": 100},
                         10_000_000, 0, H100, config="c", l2="warm")

    rows = [mk("ours", ours_ms), mk("torch_eager", eager_ms), mk("torch_compile", compile_ms),
            KR.record(name, "sdpa_flash", device, "fp16", None, 10_000_000, 0, H100,
                      reason="No available kernel", config="c")]
    KR.add_ratios(rows)
    return rows


def test_record_format_and_ratios():
    rows = _rows(0.02, 1.0, 0.5)
    for r in rows:
        assert all(k in r for k in KR.REQUIRED)
    assert rows[0]["gbps"] == pytest.approx(500.0) and rows[0]["tflops"] is None
    assert rows[0]["floor_ms"] == pytest.approx(10e6 / 3350e9 * 1e3)
    assert rows[2]["x_ours"] == pytest.approx(25.0)
    assert rows[3]["median_ms"] is None and rows[3]["unavailable"] == "No available kernel"
    assert [r["impl"] for r in KR.measured(rows)] == ["ours", "torch_eager", "torch_compile"]
    json.dumps(rows)  # serialisable as is


def test_goals():
    met = KR.goal_check("voxel_scatter", _rows(0.02, 1.0, 0.5), "cuda")
    assert met.endswith("MET") and "25.00x vs torch_compile" in met
    assert KR.goal_check("voxel_scatter", _rows(0.04, 1.0, 0.5), "cuda").endswith("MISSED")
    assert KR.goal_check("voxel_scatter", _rows(0.04, 1.0, 0.5, device="cpu"), "cpu").endswith(
        "MET")  # the 30 us bound is a GPU goal
    sg = KR.goal_check("sgru_step", _rows(0.4, 1.0, 0.5, name="sgru_step"), "cuda")
    assert "2.50x vs torch_eager" in sg and sg.count("MET") == 2
    att = KR.goal_check("window_attention.ssa", _rows(0.1, 1.0, 0.5, "window_attention.ssa"),
                        "cuda")
    assert "n/a (no baseline ran)" in att  # the only SDPA row is unavailable
    assert "ours unavailable" in KR.goal_check("voxel_scatter", _rows(1, 1, 1)[1:], "cuda")
    assert KR.goal_check("motion_postprocess", [], "cuda") is None


def test_tables_and_markdown(tmp_path):
    rows = _rows(0.02, 1.0, 0.5)
    text = KR.format_tables(rows)
    assert "== voxel_scatter c [fp16, cuda]: 10.00 MB" in text
    assert "unavailable: No available" in text
    env = {"gpu": "NVIDIA H100 80GB HBM3", "driver": "570.1", "torch": "2.11.0", "cuda": "13.0",
           "git": "abc1234"}
    path = KR.results_path(env, tmp_path)
    assert path == tmp_path / "bench" / "results" / "nvidia-h100-80gb-hbm3.md"
    md = KR.write_markdown(path, rows, env).read_text()
    for s in ("# NVIDIA H100 80GB HBM3", "| driver | 570.1 |", "| git | abc1234 |",
              "| cuda | 13.0 |", "H100: 3.35 TB/s", "| ours | warm | 20.0 |",
              "unavailable: No available kernel", "- warm L2: goal >= 10x"):
        assert s in md, s
    assert KR.results_path({}, tmp_path).name == "cpu.md"


def test_suite_wiring(tmp_path, capsys):
    out, md = tmp_path / "rows.json", tmp_path / "k.md"
    assert cli(["bench", "--suite", "--only", "bench_kernels", "--device", "cpu", "--ops", "pca",
                "--dtypes", "fp32", "--quick", "--repeats", "1", "--json", str(out),
                "--markdown", str(md)]) == 0
    rows = json.loads(out.read_text())
    impls = {r["impl"] for r in rows}
    assert {"ours", "torch_eager", "sdpa_math"} <= impls and "torch_compile" not in impls
    for r in rows:
        assert r["name"] == "window_attention.pca" and r["device"] == "cpu"
        assert isinstance(r["median_ms"], float) and r["l2"] == "warm" and "env" in r
    text = md.read_text()
    assert "torch_compile | - |" in text and "skipped (--quick" in text
    assert "goal >= 3x best SDPA path" in capsys.readouterr().out


def test_bench_sgru_step_refuses_an_unknown_dtype(monkeypatch, capsys):
    """bench_sgru_step.py --dtypes names the bad entry instead of failing later with a KeyError."""
    import sys
    from pathlib import Path
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "bench"))
    import bench_sgru_step
    monkeypatch.setattr(sys, "argv", ["bench_sgru_step.py", "--dtypes", "fp32,fp64"])
    with pytest.raises(SystemExit) as e:
        bench_sgru_step.main()
    assert e.value.code == 2
    assert "--dtypes: 'fp32,fp64': each must be one of fp32, bf16" in capsys.readouterr().err
