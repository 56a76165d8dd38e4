# SPDX-License-Identifier: Apache-2.0
"""pytest-benchmark entry of bench_kernels.py: one benchmark per (case, dtype, impl) on the
available device (CUDA if present, else CPU). Not part of the CI tests (`pytest tests`); needs
pytest-benchmark and skips without it. On the GPU machine (no network), from the wheels in .whl/:

    python -m pip install --no-index --no-deps --target /tmp/pb .whl/pytest_benchmark-*.whl \\
        .whl/py_cpuinfo-*.whl
    PYTHONPATH=/tmp/pb python -m pytest bench/ --benchmark-json out.json [-k "ssa and fp16"]

pytest-benchmark times wall clock per round; on CUDA each round synchronises, so its numbers
include one host round trip. The CUDA-event median / p90 of the same call (what bench_kernels.py
prints), bytes, FLOPs, GB/s, TFLOP/s and the floor go into each benchmark's extra_info.
Environment: PMRT_BENCH_DEVICE (cuda|cpu), PMRT_BENCH_DTYPES (comma list), PMRT_BENCH_ROUNDS
(default 100).
"""
from __future__ import annotations

import functools
import os

import pytest

pytest.importorskip("pytest_benchmark")

import torch  # noqa: E402

import bench_kernels as K  # noqa: E402  (pytest puts bench/ on sys.path: no __init__.py here)
from priormotion_rt import kernel_report as KR  # noqa: E402
from priormotion_rt.benchmark import summarize  # noqa: E402
from priormotion_rt.gpu_timing import measure  # noqa: E402

DEVICE = torch.device(os.environ.get("PMRT_BENCH_DEVICE")
                      or ("cuda" if torch.cuda.is_available() else "cpu"))
DTYPES = os.environ.get("PMRT_BENCH_DTYPES", ",".join(K.DEFAULT_DTYPES[DEVICE.type])).split(",")
ROUNDS = int(os.environ.get("PMRT_BENCH_ROUNDS", "100"))
WARMUP = 10
COMPILE_MODE = "max-autotune" if DEVICE.type == "cuda" else "default"
# Consecutive parameters share a case (same key and dtype), so a one-entry cache suffices.
PARAMS = [(k, d, i) for k in K.CASES for d in K.case_dtypes(k, DTYPES) for i in K.impl_names(k)]


@functools.lru_cache(maxsize=1)
def _case(key: str, dtype: str) -> K.Case:
    return K.build(key, dtype, DEVICE)


def _sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


@pytest.mark.parametrize("key,dtype,impl", PARAMS, ids=[f"{k}-{d}-{i}" for k, d, i in PARAMS])
def test_kernel(benchmark, key, dtype, impl):
    case = _case(key, dtype)
    notes: dict = {}
    make = K.factories(case, DEVICE, COMPILE_MODE, notes)[impl]
    with torch.inference_mode():
        try:
            fn = make()
            fn()
            _sync()
        except K.Unavailable as e:
            pytest.skip(str(e))
        except Exception as e:
            if impl == "ours" or impl == "torch_eager":
                raise  # a kernel that exists must run
            pytest.skip(f"unavailable: {K._reason(e)}")  # SDPA backend refused, compile failed

        def call():
            fn()
            _sync()

        benchmark.group = f"{case.name} {case.config} {dtype}"
        benchmark.pedantic(call, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
        stats = summarize(measure(fn, DEVICE, ROUNDS, WARMUP))
    peaks = KR.peaks_for(torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else None)
    rec = KR.record(case.name, impl, DEVICE.type, dtype, stats, case.nbytes, case.flops, peaks,
                    config=case.config, l2="warm", **{**case.notes.get(impl, {}), **notes})
    benchmark.extra_info.update({k: v for k, v in rec.items()
                                 if isinstance(v, (int, float, str)) and not isinstance(v, bool)})
