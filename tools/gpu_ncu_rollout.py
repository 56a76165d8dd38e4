# SPDX-License-Identifier: Apache-2.0
"""Nsight Compute over the fused SGRU rollout at the design's shape (fp16, B 1, latent 32, hid 64,
64 x 64, 20 steps): what a step of the persistent kernel waits on. One device call, e.g.

    NCU_SCRIPT=tools/gpu_ncu_rollout.py NCU_KERNEL=fused_rollout_kernel MODE=ncu bash tools/gpu_session.sh
    PRIORMOTION_SGRU_PHASES=1 NCU_SCRIPT=tools/gpu_ncu_rollout.py NCU_KERNEL=one_barrier_rollout_kernel \\
        MODE=ncu bash tools/gpu_session.sh

The rollout runs 4 times (the ncu line skips the first 3 launches, so the profiled one finds warm
caches as a graph replay would). Without ncu it prints CUDA-event times of the same calls.
"""
import torch

from priormotion_rt.ops import sgru_rollout


def main() -> None:
    dev, dt = torch.device("cuda"), torch.float16
    g = torch.Generator().manual_seed(0)
    latent, hid, size, steps = 32, 64, 64, 20
    fan = (latent + hid) * 9
    gw = (torch.randn(2 * hid, latent + hid, 3, 3, generator=g) / fan ** 0.5).to(dev, dt)
    cw = (torch.randn(hid, latent + hid, 3, 3, generator=g) / fan ** 0.5).to(dev, dt)
    gb = (0.1 * torch.randn(2 * hid, generator=g)).to(dev, dt)
    cb = (0.1 * torch.randn(hid, generator=g)).to(dev, dt)
    z = torch.randn(1, latent, size, size, generator=g).to(dev, dt)
    h0 = (0.8 * torch.randn(1, hid, size, size, generator=g)).to(dev, dt)
    times = []
    with torch.no_grad():
        for _ in range(4):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            sgru_rollout(z, h0, gw, gb, cw, cb, steps, "tanh", backend="native")
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end) * 1e3)
    print("sgru_rollout fp16 1 x 64 x 64, 20 steps, us a call (z terms included):",
          " ".join(f"{t:.1f}" for t in times))


if __name__ == "__main__":
    main()
