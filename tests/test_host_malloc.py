# SPDX-License-Identifier: Apache-2.0
"""The host allocator mode of CPU frames (csrc/engine/host_malloc.h): with "retain" a repeated frame
page-faults (almost) nothing; with glibc's defaults it faults its intermediates back in each
frame. Each case runs in a fresh process: the setting is process-wide and cannot be undone."""
import os
import platform
import subprocess
import sys

import pytest

import priormotion_rt as pm
from priormotion_rt import _native

pytestmark = pytest.mark.skipif(not _native.available(), reason="needs the native extension")

FRAME_FAULTS = r"""
import resource, sys, torch
import priormotion_rt as pm
from priormotion_rt.models import MotionNet
torch.set_num_threads(1)
torch.manual_seed(0)
rt = pm.Runtime(MotionNet().eval(), device="cpu", precision="fp32")
bev = torch.rand(1, 5, 256, 256, 13, generator=torch.Generator().manual_seed(1)) < 0.02
for _ in range(5):  # the heap settles (fragmentation) over the first 3-4 frames, then stays
    rt.predict_bev(bev)
windows = []  # faults of 3 frames, in up to 3 windows: the least (a run that still grew its heap
for _ in range(3):  # in the first window, 40 MB once in CI-like load, settles by the next)
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(3):
        rt.predict_bev(bev)
    windows.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    if windows[-1] == 0:
        break
print(rt.host_malloc)
print(min(windows))
"""


def _run(env_mode):
    env = dict(os.environ, PRIORMOTION_HOST_MALLOC=env_mode)
    out = subprocess.run([sys.executable, "-c", FRAME_FAULTS], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    state, faults = out.stdout.strip().splitlines()[-2:]
    return state, int(faults)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the retain mode is glibc's mallopt")
def test_retain_removes_the_page_faults_of_a_repeated_frame():
    system_state, system_faults = _run("system")
    retain_state, retain_faults = _run("retain")
    assert system_state.startswith("system") and retain_state.startswith("retain")
    # Three 256 x 256 fp32 MotionNet frames: ~30k faults (120 MB) a frame with glibc's defaults;
    # 0 once the retained heap has settled (the same peak memory: 631 MB against 628 MB).
    assert system_faults > 3 * 4000, system_faults
    assert retain_faults < system_faults / 10, (retain_faults, system_faults)


def test_bad_modes_name_the_argument(monkeypatch):
    from priormotion_rt.models import MotionNet
    with pytest.raises(ValueError, match="host_malloc must be one of"):
        pm.Runtime(MotionNet().eval(), host_malloc="keep")
    monkeypatch.setenv("PRIORMOTION_HOST_MALLOC", "cache")
    with pytest.raises(ValueError, match=r"PRIORMOTION_HOST_MALLOC.*'cache'"):
        _native.host_malloc()
