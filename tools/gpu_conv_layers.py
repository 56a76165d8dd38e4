# SPDX-License-Identifier: Apache-2.0
"""MotionNet's convolutions one by one at the engine's shapes (fp16, batch 1, channels-last), each
timed inside a CUDA graph of `--reps` back-to-back calls (per-call time = replay / reps, so launch
gaps are gone as in the engine's captured frame), by route:

  cudnn    at::cudnn_convolution_relu, cuDNN benchmark mode (what PackedConv runs)
  im2col   for the small-pixel layers: F.unfold of the NCHW copy, then one cuBLASLt GEMM with the
           bias + ReLU epilogue (torch._addmm_activation), output (pixels, Cout) = channels-last
           (cuBLAS may split K where cuDNN's tiles leave most SMs idle)
  fused    our conv3x3_fused (3x3 stride 1, C_in and C_out multiples of 32; PackedConv's
           PRIORMOTION_CONV3X3 route), checked against cuDNN's output first

with the GFLOP, the achieved TFLOP/s and the sum over the frame. Which layers sit far from the
card's tensor-core rate says where a faster route pays.

    python tools/gpu_conv_layers.py [--reps 20] [--dtype fp16]
"""
from __future__ import annotations

import argparse

import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gpu_check_ops import capture, cuda_time  # noqa: E402

# (name, frames, Cin, H_in, W_in, Cout, stride, kernel): the STPN at 256 x 256 (engine order).
LAYERS = [
    ("conv1_1", 5, 32, 256, 256, 64, 2, (3, 3)),
    ("conv1_2", 5, 64, 128, 128, 64, 1, (3, 3)),
    ("temporal1", 1, 64, 5, 16384, 64, 1, (3, 1)),
    ("conv2_1", 3, 64, 128, 128, 128, 2, (3, 3)),
    ("conv2_2", 3, 128, 64, 64, 128, 1, (3, 3)),
    ("temporal2", 1, 128, 3, 4096, 128, 1, (3, 1)),
    ("conv3_1", 1, 128, 64, 64, 256, 2, (3, 3)),
    ("conv3_2", 1, 256, 32, 32, 256, 1, (3, 3)),
    ("conv4_1", 1, 256, 32, 32, 512, 2, (3, 3)),
    ("conv4_2", 1, 512, 16, 16, 512, 1, (3, 3)),
    ("conv5_1", 1, 768, 32, 32, 256, 1, (3, 3)),
    ("conv5_2", 1, 256, 32, 32, 256, 1, (3, 3)),
    ("conv6_1", 1, 384, 64, 64, 128, 1, (3, 3)),
    ("conv6_2", 1, 128, 64, 64, 128, 1, (3, 3)),
    ("conv7_1", 1, 192, 128, 128, 64, 1, (3, 3)),
    ("conv7_2", 1, 64, 128, 128, 64, 1, (3, 3)),
    ("conv8_1", 1, 96, 256, 256, 32, 1, (3, 3)),
    ("conv8_2", 1, 32, 256, 256, 32, 1, (3, 3)),
    # PriorMotion's DSpG bodies at 64 x 64 (models/priormotion.py: dynamic 192, static 96 channels)
    ("dspg_dyn", 1, 192, 64, 64, 192, 1, (3, 3)),
    ("dspg_sta", 1, 96, 64, 64, 96, 1, (3, 3)),
]


def replay_us(fn, reps: int, repeats: int = 50) -> float:
    """Per-call time of fn inside a graph of `reps` back-to-back calls (median replay / reps)."""
    g, _ = capture(fn, calls=reps)
    for _ in range(3):
        g.replay()
    return cuda_time(g.replay, repeats, warmup=0)[0] / reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--dtype", default="fp16", choices=["fp16", "bf16"])
    a = ap.parse_args()
    dt = torch.float16 if a.dtype == "fp16" else torch.bfloat16
    dev = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}, CUDA {torch.version.cuda}, "
          f"cuDNN {torch.backends.cudnn.version()}, {a.dtype}, {a.reps} calls per graph")
    import priormotion_rt  # noqa: F401  registers torch.ops.priormotion
    fused_op = torch.ops.priormotion.conv3x3_fused
    print(f"{'layer':10} {'GEMM M x N x K':>22} {'GFLOP':>6} {'cudnn us':>9} {'TF/s':>6} "
          f"{'im2col us':>10} {'TF/s':>6} {'fused us':>9} {'TF/s':>6}")
    total = {"cudnn": 0.0, "best": 0.0, "cudnn_3x3s1": 0.0, "best_3x3s1": 0.0}
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for name, frames, cin, h, w, cout, stride, k in LAYERS:
            x = torch.randn(frames, cin, h, w, generator=g).to(dev, dt).contiguous(
                memory_format=torch.channels_last)
            wt = (torch.randn(cout, cin, *k, generator=g) / (cin * k[0] * k[1]) ** 0.5).to(dev, dt)
            wt = wt.contiguous(memory_format=torch.channels_last)
            b = torch.randn(cout, generator=g).to(dev, dt)
            pad = [1, 1] if k == (3, 3) else [0, 0]  # the temporal (3, 1) conv: T 5 -> 3, 3 -> 1
            ho, wo = (h + 2 * pad[0] - k[0]) // stride + 1, (w + 2 * pad[1] - k[1]) // stride + 1
            m, kk = frames * ho * wo, cin * k[0] * k[1]
            gflop = 2 * m * cout * kk / 1e9

            def cudnn():
                return torch.cudnn_convolution_relu(x, wt, b, [stride] * 2, pad, [1, 1], 1)

            t_cudnn = replay_us(cudnn, a.reps)
            t_im2col = float("nan")
            if m <= 4096 and k == (3, 3):
                w2 = wt.reshape(cout, kk).t()  # (K, Cout) over (c, ky, kx) rows, as unfold's

                def im2col():
                    cols = F.unfold(x.contiguous(), 3, padding=1, stride=stride)  # (1, K, L)
                    return torch._addmm_activation(b, cols[0].t(), w2)

                ref = cudnn().permute(0, 2, 3, 1).reshape(m, cout).float()
                err = (im2col().float() - ref).abs().max().item()
                assert err < 0.05 * ref.abs().max().item() + 1e-2, (name, err)
                t_im2col = replay_us(im2col, a.reps)
            t_fused = float("nan")
            if stride == 1 and k == (3, 3) and cin % 32 == 0 and cout % 32 == 0:
                b32 = b.float()

                def fused():
                    return fused_op(x, wt, b32, None, True)

                ref = cudnn().float()
                err = (fused().float() - ref).abs().max().item()
                assert err < 0.02 * ref.abs().max().item() + 1e-2, (name, "fused", err)
                t_fused = replay_us(fused, a.reps)
                total["cudnn_3x3s1"] += t_cudnn
                total["best_3x3s1"] += min(t_cudnn, t_fused)
            best = min(t for t in (t_cudnn, t_im2col, t_fused) if t == t)
            total["cudnn"] += t_cudnn
            total["best"] += best
            tf = lambda t: gflop / t * 1e3 if t == t else float("nan")  # noqa: E731  TFLOP/s
            print(f"{name:10} {f'{m} x {cout} x {kk}':>22} {gflop:6.2f} {t_cudnn:9.1f} {tf(t_cudnn):6.0f} "
                  f"{t_im2col:10.1f} {tf(t_im2col):6.0f} {t_fused:9.1f} {tf(t_fused):6.0f}")
    print(f"sum: cudnn {total['cudnn']:.1f} us, best route per layer {total['best']:.1f} us; "
          f"the 3x3 stride-1 layers: cudnn {total['cudnn_3x3s1']:.1f} us, with conv3x3_fused where "
          f"faster {total['best_3x3s1']:.1f} us")


if __name__ == "__main__":
    main()
