# SPDX-License-Identifier: Apache-2.0
"""tools/gpu_reduce_order.py (it finds the order in which ATen's CUDA mean adds 4 values): its
enumeration on the CPU, where ATen's mean of 4 values is a running sum."""
import importlib.util
import pathlib

import torch

TOOL = pathlib.Path(__file__).resolve().parents[1] / "tools" / "gpu_reduce_order.py"


def _tool():
    spec = importlib.util.spec_from_file_location("gpu_reduce_order", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_order_of_four_values_and_the_cpu_running_sum():
    m = _tool()
    trees = m.orders([0, 1, 2, 3])
    assert len(trees) == 18 and len({m.name(t) for t in trees}) == 18
    x = torch.randn(4096, 4, generator=torch.Generator().manual_seed(0)) * 20
    shares = {m.name(t): torch.eq(m.evaluate(t, x) * 0.25, x.mean(-1)).double().mean().item()
              for t in trees}
    best = max(shares, key=shares.get)
    assert shares[best] == 1.0, shares  # (some order is ATen's: the tool reports which)
    assert sorted(shares.values())[-2] < 1.0  # the orders are told apart
