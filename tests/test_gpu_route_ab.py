# SPDX-License-Identifier: Apache-2.0
"""tools/gpu_route_ab.py (the in-process route A/B the GPU sessions run): its environment parsing,
that it restores the environment, and a smoke run on the CPU (one engine per environment, the
table's fields, the outputs' sanity check), so the tool works when a device session needs it."""
import json
import os
import sys
from pathlib import Path

import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "tools"))
import gpu_route_ab as ab  # noqa: E402

from priormotion_rt import _native  # noqa: E402


def test_parse_env():
    assert ab.parse_env("default") == {} and ab.parse_env("  ") == {}
    assert ab.parse_env("A=1  B=x=y") == {"A": "1", "B": "x=y"}
    for bad in ("A", "=1", "A=1 B"):
        with pytest.raises(SystemExit, match="NAME=VALUE"):
            ab.parse_env(bad)


def test_env_set_restores(monkeypatch):
    monkeypatch.setenv("PMRT_AB_SET", "old")
    monkeypatch.delenv("PMRT_AB_NEW", raising=False)
    with ab.env_set({"PMRT_AB_SET": "new", "PMRT_AB_NEW": "1"}):
        assert os.environ["PMRT_AB_SET"] == "new" and os.environ["PMRT_AB_NEW"] == "1"
    assert os.environ["PMRT_AB_SET"] == "old" and "PMRT_AB_NEW" not in os.environ


@pytest.mark.skipif(not (_native.available() and hasattr(_native._C, "MotionNetEngine")),
                    reason="needs the native extension's MotionNet engine")
def test_cpu_smoke_run(tmp_path):
    """Two MotionNet engines on the CPU (the Winograd route on and off), one round of one frame:
    every row has its times, the second its paired difference and an output difference of
    float32 round-off (the two routes compute the same function)."""
    out = tmp_path / "ab.json"
    ab.main(["--device", "cpu", "--model", "motionnet", "--precision", "fp32", "--rounds", "1",
             "--frames", "1", "--warmup", "1", "--json", str(out),
             "--envs", "default;PRIORMOTION_CONV3X3_WINOGRAD=0"])
    res = json.loads(out.read_text())
    first, second = res["rows"]
    assert first["env"] == "default" and len(first["round_medians_us"]) == 1
    assert first["median_us"] > 0 and "paired_diff_us" not in first
    assert len(second["paired_diff_us"]) == 1 and second["rounds_faster"] in (0, 1)
    assert 0 <= second["max_abs_output_diff"] < 1e-3
    assert "PRIORMOTION_CONV3X3_WINOGRAD" not in os.environ
