# SPDX-License-Identifier: Apache-2.0
"""cuDNN's fused conv + bias (+ add) + ReLU, as the engines' PackedConv runs it, at the shapes of
tools/gpu_probe_wgmma_conv.cu, timed the same way (channels-last fp16, cuDNN benchmark mode, 20
launches a CUDA graph, 50 replays): the baseline the wgmma probe's times compare with. Needs torch
only (no extension build).

    python tools/gpu_probe_conv_cudnn.py
"""
from __future__ import annotations

import torch

SHAPES = [  # (cin, cout, add) as in the probe's main()
    (192, 192, True), (192, 192, False), (128, 192, False), (96, 96, False), (128, 128, False)]


def main() -> None:
    torch.backends.cudnn.benchmark = True
    dev = torch.device("cuda")
    print(torch.cuda.get_device_name(dev), torch.__version__, "cudnn", torch.backends.cudnn.version())
    for cin, cout, add in SHAPES:
        x = torch.randn(1, cin, 64, 64, device=dev, dtype=torch.half).contiguous(memory_format=torch.channels_last)
        w = (torch.randn(cout, cin, 3, 3, device=dev, dtype=torch.half) / (9 * cin) ** 0.5).contiguous(
            memory_format=torch.channels_last)
        b = torch.randn(cout, device=dev, dtype=torch.half) * 0.1
        z = torch.randn(1, cout, 64, 64, device=dev, dtype=torch.half).contiguous(memory_format=torch.channels_last)

        def f():
            if add:
                return torch.cudnn_convolution_add_relu(x, w, z, 1.0, b, (1, 1), (1, 1), (1, 1), 1)
            return torch.cudnn_convolution_relu(x, w, b, (1, 1), (1, 1), (1, 1), 1)
        for _ in range(3):
            f()
        torch.cuda.synchronize()
        s = torch.cuda.Stream()
        g = torch.cuda.CUDAGraph()
        with torch.cuda.stream(s):
            f()
            torch.cuda.synchronize()
            with torch.cuda.graph(g, stream=s):
                for _ in range(20):
                    f()
        for _ in range(5):
            g.replay()
        e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        e0.record()
        for _ in range(50):
            g.replay()
        e1.record()
        torch.cuda.synchronize()
        us = e0.elapsed_time(e1) * 1e3 / (50 * 20)
        flop = 2.0 * 64 * 64 * cout * 9 * cin
        print(f"cudnn cin {cin:3d} cout {cout:3d} add {int(add)}  {us:7.2f} us  {flop / us * 1e-6:6.1f} TFLOP/s")


if __name__ == "__main__":
    main()
