# SPDX-License-Identifier: Apache-2.0
"""examples/cpp_host, a C++ host of the installed CMake package, against the Python runtime on the
same checkpoint file (MotionNet and PriorMotion) and the bundled sweeps. .ci/run builds it and sets PRIORMOTION_CPP_HOST; elsewhere
the test skips, naming the variable."""
import os
import subprocess
from pathlib import Path

import pytest
import torch

import priormotion_rt as pm
from priormotion_rt.models import MotionNet
from priormotion_rt.pointio import load_sample

HOST = os.environ.get("PRIORMOTION_CPP_HOST")
pytestmark = pytest.mark.skipif(not HOST or not Path(HOST).exists(),
                                reason="PRIORMOTION_CPP_HOST (the built examples/cpp_host binary) not set")


def _sweep_files(sweeps, folder):
    """The sweeps as nuScenes .pcd.bin files (float32 x 5), the host's input."""
    files = []
    for i, s in enumerate(sweeps):
        f = folder / f"sweep{i}.pcd.bin"
        s.astype("float32").tofile(f)
        files.append(str(f))
    return files


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cpp_host_equals_the_python_runtime(tmp_path, precision):
    torch.manual_seed(0)
    ckpt = tmp_path / "motionnet.pth"
    # The official training-dict layout; a plain dict (libtorch cannot rebuild a saved OrderedDict).
    torch.save({"model_state_dict": {f"module.{k}": v for k, v in MotionNet().state_dict().items()}},
               ckpt)
    sweeps = load_sample()
    files = _sweep_files(sweeps, tmp_path)
    out = tmp_path / "out.pt"
    run = subprocess.run([HOST, str(ckpt), str(out), *files, precision], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    names = ("displacement", "keep_mask", "increments", "class_logits", "state_logits")
    got = dict(zip(names, torch.load(out, weights_only=True)))
    p = pm.Runtime(str(ckpt), precision=precision).predict(sweeps)
    assert torch.equal(got["increments"], p.increments)
    assert torch.equal(got["class_logits"], p.category_logits)
    assert torch.equal(got["state_logits"], p.state_logits)
    assert torch.equal(got["displacement"], p.displacement)
    assert torch.equal(got["keep_mask"], p.keep_mask)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cpp_host_runs_a_priormotion_checkpoint(tmp_path, precision):
    """The same host on a PriorMotion file: the C++ PriorMotionEngine, as pm.Runtime runs it."""
    from priormotion_rt import checkpoint as ckpt_io
    from priormotion_rt.models.priormotion import build_priormotion
    model = build_priormotion(seed=3)
    ckpt = tmp_path / "priormotion.pth"
    ckpt_io.save_priormotion(ckpt, model.config.to_dict(), model.state_dict())
    sweeps = load_sample()
    files = _sweep_files(sweeps, tmp_path)
    out = tmp_path / "out.pt"
    run = subprocess.run([HOST, str(ckpt), str(out), *files, precision], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "priormotion" in run.stdout
    names = ("displacement", "keep_mask", "increments", "class_logits", "state_logits")
    got = dict(zip(names, torch.load(out, weights_only=True)))
    p = pm.Runtime(str(ckpt), precision=precision).predict(sweeps)
    assert torch.equal(got["increments"], p.increments)
    assert torch.equal(got["class_logits"], p.category_logits)
    assert torch.equal(got["displacement"], p.displacement)
    assert torch.equal(got["keep_mask"], p.keep_mask)


def test_cpp_host_reports_bad_input(tmp_path):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 7)
    run = subprocess.run([HOST, str(bad), str(tmp_path / "o.pt")] + [str(bad)] * 5,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "not a torch.save zip archive" in run.stderr
