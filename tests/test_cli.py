# SPDX-License-Identifier: Apache-2.0
"""The command line: info, predict (all point formats), bench --json, and its error paths."""
import json

import numpy as np
import pytest
import torch

from priormotion_rt import pointio
from priormotion_rt.cli import main as cli

from conftest import ISA_CAPABILITIES, run_under_capability


def test_info(capsys):
    assert cli(["info"]) == 0
    out = capsys.readouterr().out
    assert "native extension: loaded" in out and "CUDA" in out and "torch" in out


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_info_names_the_cpu_kernels_vector_width(capability):
    """build_info / `info` report the width the CPU kernels take: the widest this CPU and
    ATEN_CPU_CAPABILITY allow (common/avx512_load.h, avx2_vec.h: supported())."""
    want = {"default": "portable", "avx2": "avx2", "avx512": "avx512"}[capability]
    run_under_capability(capability, f"""
        import contextlib, io
        from priormotion_rt import _native
        from priormotion_rt.cli import main
        assert _native.build_info()["cpu_kernels_isa"] == {want!r}, _native.build_info()
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["info"]) == 0
        assert "CPU kernels run: {want} paths" in out.getvalue(), out.getvalue()
        print("ok")
    """)


def test_info_names_the_cpu_bf16_route(capsys, monkeypatch):
    """Whether bf16 convolutions run natively or widened (frozen/conv.py: widens) on this CPU."""
    from priormotion_rt.frozen.conv import supports_packing
    if not supports_packing(torch.device("cpu"), torch.float32):
        pytest.skip("torch built without oneDNN")
    monkeypatch.setenv("PRIORMOTION_ONEDNN_WIDEN", "1")
    assert cli(["info"]) == 0
    assert "CPU bf16: widened" in capsys.readouterr().out


@pytest.fixture(scope="module")
def sweep_files(tmp_path_factory):
    """The bundled sample written as nuScenes .pcd.bin, KITTI .bin and .npy files."""
    d = tmp_path_factory.mktemp("sweeps")
    sweeps = pointio.load_sample()
    files = {"nuscenes": [], "kitti": [], "npy": []}
    for i, s in enumerate(sweeps):
        files["nuscenes"].append(d / f"s{i}.pcd.bin")
        s.astype(np.float32).tofile(files["nuscenes"][-1])
        files["kitti"].append(d / f"s{i}.bin")
        s[:, :4].astype(np.float32).tofile(files["kitti"][-1])
        files["npy"].append(d / f"s{i}.npy")
        np.save(files["npy"][-1], s[:, :3])
    return sweeps, files


@pytest.mark.parametrize("fmt", ["nuscenes", "kitti", "npy"])
def test_read_points_formats(sweep_files, fmt):
    sweeps, files = sweep_files
    for s, f in zip(sweeps, files[fmt]):
        pts = pointio.read_points(f)
        assert pts.dtype == np.float32 and np.array_equal(pts[:, :3], s[:, :3])


def test_read_points_errors(tmp_path):
    (tmp_path / "bad.pcd.bin").write_bytes(b"\x00" * 22)  # not a whole number of 5-float points
    with pytest.raises(ValueError, match="not a whole number of nuscenes points"):
        pointio.read_points(tmp_path / "bad.pcd.bin")
    with pytest.raises(FileNotFoundError, match="point file not found"):
        pointio.read_points(tmp_path / "none.bin")
    with pytest.raises(ValueError, match="cannot tell the point format"):
        pointio.read_points(__file__)
    np.save(tmp_path / "bad.npy", np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"expected an \(N, >=3\) float array"):
        pointio.read_points(tmp_path / "bad.npy")


def test_predict_writes_outputs(sweep_files, conformance_checkpoint, tmp_path, capsys):
    _, files = sweep_files
    out = tmp_path / "out.npz"
    assert cli(["predict", "--checkpoint", str(conformance_checkpoint), "--sweeps",
                *map(str, files["nuscenes"]), "--out", str(out)]) == 0
    d = np.load(out)
    assert d["displacement"].shape == (20, 2, 256, 256) and d["keep_mask"].shape == (256, 256)
    assert 0 < d["keep_mask"].sum() < 256 * 256
    assert "kept cells" in capsys.readouterr().out


def test_predict_errors(sweep_files, tmp_path, capsys):
    _, files = sweep_files
    assert cli(["predict", "--sweeps", *map(str, files["npy"][:4]), "--out", str(tmp_path / "o.npz")]) == 2
    assert "--sweeps takes 5 files" in capsys.readouterr().err
    assert cli(["predict", "--checkpoint", str(tmp_path / "missing.pth"), "--sweeps",
                *map(str, files["npy"]), "--out", str(tmp_path / "o.npz")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_bench_json(tmp_path, capsys):
    path = tmp_path / "rows.json"
    assert cli(["bench", "--quick", "--repeats", "1", "--threads", "2", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())
    names = {(r["name"], r.get("stage")) for r in rows}
    assert ("frame.motionnet", None) in names and ("frame.motionnet", "voxelize") in names
    for r in rows:
        assert {"name", "impl", "device", "dtype", "batch", "median_ms", "p90_ms"} <= set(r)
        assert r["median_ms"] > 0
    out = capsys.readouterr().out
    assert "frame.motionnet" in out and "environment:" in out
    torch.set_num_threads(2)
