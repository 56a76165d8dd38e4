# SPDX-License-Identifier: Apache-2.0
"""The cases of bench_kernels.py: each op at its realistic shapes, its inputs on the device, its
plain PyTorch reference (also what torch.compile gets) and its own implementations (ours, SDPA).
Shapes come from bench_voxel_scatter / bench_window_attention / bench_sgru_step (reused, not
copied). Building a case allocates its inputs; nothing is timed here except the eager baseline's
choice of memory format (its best case)."""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "bench")]
import bench_sgru_step as SG  # noqa: E402
import bench_window_attention as WA  # noqa: E402
from bench_voxel_scatter import load_sweeps  # noqa: E402

from priormotion_rt import _native  # noqa: E402
from priormotion_rt import kernel_report as KR  # noqa: E402
from priormotion_rt.benchmark import summarize  # noqa: E402
from priormotion_rt.gpu_timing import measure  # noqa: E402
from priormotion_rt.models.dspg import SGRU  # noqa: E402
from priormotion_rt.ops import (attention_mlp, attention_mlp_reference,  # noqa: E402
                                fsd_corner_decode, fsd_corner_decode_reference, fsd_corner_weight,
                                fsd_decode, fsd_decode_reference, fsd_tapsum_decode,
                                fsd_tapsum_decode_reference, fsd_tapsum_weight, layer_norm_rows, layer_norm_rows_reference, motion_heads,  # noqa: E402
                                lstm_final_state, lstm_final_state_reference, occupancy_conv,
                                occupancy_stem,
                                motion_outputs, motion_outputs_reference,
                                motion_postprocess, motion_postprocess_reference,  # noqa: E402
                                sgru_forward, sgru_step, sgru_z_terms, stable_topk, upsample_concat, conv3x3_fused,
                                conv3x3_winograd, conv3x3_winograd_weight,
                                upsample_concat_reference, voxel_cells, voxel_cells_reference,
                                voxel_scatter, voxel_scatter_reference)
from priormotion_rt.ops.voxel_scatter import output_shape  # noqa: E402

DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}
INDEX_DTYPES = {"int32": torch.int32, "int64": torch.int64}  # voxel_cells' dtype: its offsets'
DEFAULT_DTYPES = {"cuda": ("fp16", "bf16", "fp32"), "cpu": ("fp32", "bf16")}
NAMES = {"voxel_scatter": "voxel_scatter", "voxel_cells": "voxel_cells",
         "tsa": "window_attention.tsa",
         "ssa_shift0": "window_attention.ssa", "ssa_shift4": "window_attention.ssa",
         "pca": "window_attention.pca", "sgru_step": "sgru_step", "sgru_rollout": "sgru_rollout",
         "upsample_concat": "upsample_concat", "motion_postprocess": "motion_postprocess",
         "motion_outputs": "motion_outputs",
         "layer_norm_rows": "layer_norm_rows", "attention_mlp_tsa": "attention_mlp",
         "attention_mlp_swin": "attention_mlp", "lstm_final_state": "lstm_final_state",
         "occupancy_conv": "occupancy_conv", "occupancy_stem": "occupancy_stem",
         "motion_heads": "motion_heads", "fsd_decode": "fsd_decode",
         "fsd_corner_decode": "fsd_corner_decode", "fsd_tapsum_decode": "fsd_tapsum_decode",
         "stable_topk_b1": "stable_topk",
         "stable_topk_b8": "stable_topk", "conv3x3_conv8_1": "conv3x3_fused",
         "conv3x3_conv7_2": "conv3x3_fused", "conv3x3_dspg_body": "conv3x3_fused",
         "conv3x3_conv5_1": "conv3x3_fused", "conv3x3_conv6_1": "conv3x3_fused",
         "conv3x3_conv3_2": "conv3x3_fused", "conv3x3_conv4_2": "conv3x3_fused",
         "conv3x3_conv6_2": "conv3x3_fused", "conv3x3_conv7_1": "conv3x3_fused",
         "conv3x3_winograd_conv1_2": "conv3x3_winograd", "conv3x3_winograd_conv2_2": "conv3x3_winograd",
         "conv3x3_winograd_heads": "conv3x3_winograd", "conv3x3_winograd_dspg_body": "conv3x3_winograd"}
CASES = tuple(NAMES)
CASE_DTYPES = {"lstm_final_state": ("fp32",),  # ops with fewer dtypes than the suite's
               "stable_topk_b1": ("fp32",), "stable_topk_b8": ("fp32",),
               "voxel_cells": tuple(INDEX_DTYPES)}  # ops whose dtype is an index dtype
SDPA = ("sdpa_flash", "sdpa_efficient", "sdpa_cudnn", "sdpa_math")  # the backends issue 5 names


class Unavailable(RuntimeError):
    """This implementation does not exist for the device / dtype (not a failure of the suite)."""


@dataclass
class Case:
    key: str
    config: str
    nbytes: int
    flops: int
    ref: tuple  # (callable, args): the plain PyTorch reference, also what torch.compile gets
    impls: dict  # impl -> zero-argument factory returning the callable to time
    tol: float = 0.0  # max |diff| against the reference (0: bit-exact)
    notes: dict = field(default_factory=dict)  # impl -> extra record fields

    @property
    def name(self) -> str:
        return NAMES[self.key]


def case_dtypes(key: str, dtypes) -> tuple[str, ...]:
    """The requested dtypes the case exists in. A case whose dtype is an index dtype (voxel_cells)
    runs at the requested int32 / int64, or at all of its own where none was requested (the float
    dtypes of the other cases say nothing about it)."""
    own = CASE_DTYPES.get(key, tuple(DTYPES))
    got = tuple(d for d in dtypes if d in own)
    if not got and all(d in INDEX_DTYPES for d in own):
        return own
    return got


def impl_names(key: str) -> tuple[str, ...]:
    """The implementations a case is benchmarked with (statically: pytest parametrises on it)."""
    base = ("ours", "torch_eager", "torch_compile")
    if key == "lstm_final_state":
        return base + ("torch_lstm",)
    if key in ("occupancy_stem", "motion_heads", "fsd_corner_decode"):
        return base + ("unfused",)
    if key == "fsd_tapsum_decode":
        return base + ("corners",)
    if key == "fsd_decode":
        return base + ("per_step",)
    if key in CONV3X3_SHAPES:
        return base + ("cudnn_fused",)
    return base + (SDPA if NAMES[key].startswith("window_attention.") else ())


def _need_kernel(op: str, dev: torch.device) -> None:
    if not _native.available():
        raise Unavailable(f"native extension not loaded ({_native.IMPORT_ERROR})")
    if not _native.has_kernel(op, dev):
        raise Unavailable(f"this build has no {dev.type} kernel of priormotion::{op}")


def _elem(dtype: str) -> int:
    return KR.ELEM[dtype]


# ------------------------------------------------------------------------------------------------
# Case builders: (dtype name, device) -> Case

def build_voxel_scatter(dtype: str, dev: torch.device) -> Case:
    sweeps, src = load_sweeps()
    pts = [torch.from_numpy(s).to(dev) for s in sweeps]
    dt, n = DTYPES[dtype], sum(len(s) for s in sweeps)
    shape = output_shape(len(pts), layout="frames")
    nbytes, flops = KR.voxel_scatter_cost(n, math.prod(shape), _elem(dtype))

    def ref(points):
        return voxel_scatter_reference(points, dtype=dt, layout="frames")

    def ours():
        _need_kernel("voxel_scatter", dev)
        return lambda: voxel_scatter(pts, dtype=dt, layout="frames", backend="native")

    return Case("voxel_scatter", f"{n} pts -> {'x'.join(map(str, shape))}", nbytes, flops,
                (ref, (pts,)), {"ours": ours})


def build_voxel_cells(dtype: str, dev: torch.device) -> Case:
    """voxel_scatter's input (the same 5 sweeps, list form, "frames" grid) -> one cell offset per
    point, of the index dtype (int32: what the CUDA engine stages to the GPU)."""
    sweeps, src = load_sweeps()
    pts = [torch.from_numpy(s).to(dev) for s in sweeps]
    dt, n = INDEX_DTYPES[dtype], sum(len(s) for s in sweeps)
    shape = output_shape(len(pts), layout="frames")
    nbytes, flops = KR.voxel_cells_cost(n, _elem(dtype))

    def ref(points):
        return voxel_cells_reference(points, dtype=dt, layout="frames")

    def ours():
        _need_kernel("voxel_cells", dev)
        return lambda: voxel_cells(pts, dtype=dt, layout="frames", backend="native")

    return Case("voxel_cells", f"{n} pts -> {n} offsets into {'x'.join(map(str, shape))}", nbytes,
                flops, (ref, (pts,)), {"ours": ours})


def build_attention(key: str, dtype: str, dev: torch.device) -> Case:
    dt = DTYPES[dtype]
    g, c, e = WA.GRID * WA.GRID, WA.C, _elem(dtype)
    if key == "tsa":
        wc, op = WA.case_tsa(dt, dev), "window_attention_tsa"
        t = WA.T_STEPS
        cost = KR.attention_cost(g * t * t, c, g * t * 3 * c, g * t * c, e)
    elif key.startswith("ssa"):
        wc, op = WA.case_ssa(dt, int(key[-1]), dev), "window_attention_ssa"
        w2 = WA.WINDOW * WA.WINDOW
        cost = KR.attention_cost(g * w2, c, g * 3 * c, g * c, e,
                                 extra_bytes=(2 * WA.WINDOW - 1) ** 2 * WA.HEADS * 4)
    else:
        wc, op = WA.case_pca(dt, dev), "window_attention_pca"
        cost = KR.attention_cost(g * WA.N_INS, c, g * c + 2 * WA.N_INS * c, g * c, e,
                                 extra_bytes=WA.N_INS)

    def ours():
        _need_kernel(op, dev)
        return wc["ours"]

    impls = {"ours": ours}
    backends = WA.sdpa_backends()
    for name in SDPA:
        if name in backends:
            impls[name] = lambda b=backends[name]: WA.with_backend(wc["sdpa"], b)
        else:
            impls[name] = lambda n=name: _raise(Unavailable(f"torch {torch.__version__} has no "
                                                            f"{n}"))
    return Case(key, wc["config"], *cost, wc["core"], impls,
                tol=0.02 if dtype == "fp32" else 0.1)


def _raise(e: Exception):
    raise e


def _best_layout(fn_by_layout: dict, dev: torch.device) -> str:
    """The faster memory format for the eager baseline (its best case), by a short warm timing."""
    t = {k: summarize(measure(f, dev, repeats=10, warmup=3))["median_ms"]
         for k, f in fn_by_layout.items()}
    return min(t, key=t.get)


def _sgru(dtype: str, dev: torch.device):
    torch.manual_seed(0)
    dt = DTYPES[dtype]
    sgru = SGRU(SG.LATENT, SG.HID, SG.STEPS).eval().to(dev, dt)
    z = torch.randn(SG.B, SG.LATENT, SG.H, SG.W).to(dev, dt)
    h0 = (0.5 * torch.randn(SG.B, SG.HID, SG.H, SG.W)).to(dev, dt)
    return sgru, z, h0


def build_sgru_step(dtype: str, dev: torch.device) -> Case:
    sgru, z, h0 = _sgru(dtype, dev)
    cl = torch.channels_last
    gz, cz = sgru_z_terms(z, sgru.gates.weight, sgru.gates.bias, sgru.candidate.weight,
                          sgru.candidate.bias)
    wg = sgru.gates.weight[:, SG.LATENT:].contiguous()
    wc = sgru.candidate.weight[:, SG.LATENT:].contiguous()
    eager = SG.EagerStep(wg, wc).eval()
    acts = {"contiguous": (h0, gz, cz),
            "channels_last": tuple(t.contiguous(memory_format=cl) for t in (h0, gz, cz))}
    layout = _best_layout({k: (lambda a=a: eager(*a)) for k, a in acts.items()}, dev)

    def ours():
        _need_kernel("sgru_step", dev)
        return lambda: sgru_step(*acts["channels_last"], wg, wc, backend="native")

    nbytes, flops = KR.sgru_step_cost(SG.B, SG.HID, SG.H, SG.W, _elem(dtype))
    return Case("sgru_step", f"B={SG.B} hid={SG.HID} {SG.H}x{SG.W}", nbytes, flops,
                (eager, acts[layout]), {"ours": ours}, tol=0.02 if dtype == "fp32" else 0.1,
                notes={"ours": {"layout": "channels_last"}, "torch_eager": {"layout": layout},
                       "torch_compile": {"layout": layout}})


def build_sgru_rollout(dtype: str, dev: torch.device) -> Case:
    sgru, z, h0 = _sgru(dtype, dev)
    cl = torch.channels_last
    acts = {"contiguous": (z, h0),
            "channels_last": (z.contiguous(memory_format=cl), h0.contiguous(memory_format=cl))}
    layout = _best_layout({k: (lambda a=a: sgru(*a)) for k, a in acts.items()}, dev)

    def ours():
        _need_kernel("sgru_rollout", dev)
        return lambda: sgru_forward(sgru, *acts["channels_last"], backend="native")

    def per_step():
        """The op's per-step path (cuDNN convolutions between our gate passes, 4 launches a step),
        which fp16/bf16 on CUDA replaced with one fused kernel: $PRIORMOTION_SGRU_FUSED=0 around
        each call (the op reads it per call, a graph at its capture)."""
        _need_kernel("sgru_rollout", dev)

        def run():
            old = os.environ.get("PRIORMOTION_SGRU_FUSED")
            os.environ["PRIORMOTION_SGRU_FUSED"] = "0"
            try:
                return sgru_forward(sgru, *acts["channels_last"], backend="native")
            finally:
                if old is None:
                    del os.environ["PRIORMOTION_SGRU_FUSED"]
                else:
                    os.environ["PRIORMOTION_SGRU_FUSED"] = old
        return run

    impls = {"ours": ours}
    if dev.type == "cuda" and dtype != "fp32":  # fp32 has no fused path: per_step is ours
        impls["per_step"] = per_step
    nbytes, flops = KR.sgru_rollout_cost(SG.B, SG.HID, SG.LATENT, SG.H, SG.W, SG.STEPS,
                                         _elem(dtype))
    return Case("sgru_rollout", f"{SG.STEPS} steps B={SG.B} hid={SG.HID} {SG.H}x{SG.W}", nbytes,
                flops, (sgru, acts[layout]), impls,
                tol=0.05 if dtype == "fp32" else 0.2,
                notes={"ours": {"layout": "channels_last"}, "torch_eager": {"layout": layout},
                       "torch_compile": {"layout": layout}})


def build_motion_postprocess(dtype: str, dev: torch.device) -> Case:
    dt, t, classes, hw = DTYPES[dtype], 20, 5, 256
    g = torch.Generator().manual_seed(3)
    inc = (0.05 * torch.randn(1, t, 2, hw, hw, generator=g)).to(dev, dt)
    cls = torch.randn(1, classes, hw, hw, generator=g).to(dev, dt)
    st = torch.randn(1, 2, hw, hw, generator=g).to(dev, dt)

    def ours():
        _need_kernel("motion_postprocess", dev)
        return lambda: motion_postprocess(inc, cls, st, backend="native")

    nbytes, flops = KR.motion_postprocess_cost(1, t, classes, hw, hw, _elem(dtype))
    return Case("motion_postprocess", f"T={t} {classes} classes {hw}x{hw}", nbytes, flops,
                (motion_postprocess_reference, (inc, cls, st)), {"ours": ours})


def build_motion_outputs(dtype: str, dev: torch.device) -> Case:
    """The engines' frame tail at 256 x 256 in the PriorMotion engine's layout (logits as slices
    of one channels-last head output). "unfused": the three float32 casts and the native
    motion_postprocess (the engines' tail before the op)."""
    dt, t, classes, hw = DTYPES[dtype], 20, 5, 256
    g = torch.Generator().manual_seed(4)
    inc = (0.05 * torch.randn(1, t, 2, hw, hw, generator=g)).to(dev, dt)
    y = torch.randn(1, 8, hw, hw, generator=g).to(dev, dt).contiguous(memory_format=torch.channels_last)
    cls, st = y[:, :classes], y[:, classes:classes + 2]

    def ours():
        _need_kernel("motion_outputs", dev)
        return lambda: motion_outputs(inc, cls, st, backend="native")

    def unfused():
        _need_kernel("motion_postprocess", dev)

        def run():
            i, c, s = inc.float(), cls.float(), st.float()
            return (i, c, s) + tuple(motion_postprocess(i, c, s, backend="native"))
        return run

    nbytes, flops = KR.motion_outputs_cost(1, t, classes, hw, hw, _elem(dtype))
    return Case("motion_outputs", f"T={t} {classes} classes {hw}x{hw}, channels-last logits",
                nbytes, flops, (motion_outputs_reference, (inc, cls, st)),
                {"ours": ours, "unfused": unfused})


def build_upsample_concat(dtype: str, dev: torch.device) -> Case:
    """STPN's last decoder input (8_1, the largest): up(x_7) | max over the 5 frames of x, with
    the channels-last activations of the frozen plan."""
    dt, cl, cs, hw, s, frames = DTYPES[dtype], 64, 32, 128, 2, 5
    g, mf = torch.Generator().manual_seed(4), torch.channels_last
    low = torch.randn(1, cl, hw, hw, generator=g).to(dev, dt).contiguous(memory_format=mf)
    skip = torch.randn(frames, cs, hw * s, hw * s, generator=g).to(dev, dt).contiguous(
        memory_format=mf)

    def ours():
        _need_kernel("upsample_concat", dev)
        return lambda: upsample_concat(low, skip, s, frames, backend="native")

    nbytes, flops = KR.upsample_concat_cost(1, cl, cs, hw, hw, s, frames, _elem(dtype))
    return Case("upsample_concat", f"STPN 8_1: {cl}@{hw}^2 x{s} | max of {frames}x{cs}@"
                f"{hw * s}^2", nbytes, flops,
                (upsample_concat_reference, (low, skip, s, frames)), {"ours": ours})


def build_fsd_decode(dtype: str, dev: torch.device) -> Case:
    """PriorMotion's FSD decode of one frame: 20 steps of (1, 16*32, 65, 65) corners over one
    (1, 32, 256, 256) base -> (1, 20, 2, 256, 256), the corners a (T, B) buffer viewed (B, T) as
    the engine's batched corner conv leaves them. "per_step": 20 one-step calls and a stack (the
    engine's path before session 9)."""
    dt, b, t, c, k, h, s = DTYPES[dtype], 1, 20, 32, 2, 64, 4
    g, mf = torch.Generator().manual_seed(9), torch.channels_last
    maps = torch.randn(t * b, s * s * c, h + 1, h + 1, generator=g).to(dev, dt).contiguous(
        memory_format=mf)
    corners = maps.view(t, b, *maps.shape[1:]).transpose(0, 1)
    base = torch.randn(b, c, h * s, h * s, generator=g).to(dev, dt).contiguous(memory_format=mf)
    w2, b2 = (torch.randn(k, c, generator=g) / 6).to(dev), torch.randn(k, generator=g).to(dev)

    def ours():
        _need_kernel("fsd_decode", dev)
        return lambda: fsd_decode(corners, base, w2, b2, s, backend="native")

    def per_step():
        _need_kernel("fsd_decode", dev)
        return lambda: torch.stack([fsd_decode(maps[i * b:(i + 1) * b], base, w2, b2, s,
                                               backend="native") for i in range(t)], 1)

    nbytes, flops = KR.fsd_decode_cost(b, t, c, k, h, h, s, _elem(dtype))
    return Case("fsd_decode", f"{t} steps of {s * s * c}@{h + 1}^2 corners + {c}@{h * s}^2 base -> "
                f"{k} channels", nbytes, flops, (fsd_decode_reference, (corners, base, w2, b2, s)),
                {"ours": ours, "per_step": per_step},
                tol={"fp32": 1e-4, "fp16": 2e-2, "bf16": 1e-1}[dtype])


def build_fsd_corner_decode(dtype: str, dev: torch.device) -> Case:
    """PriorMotion's whole FSD after the rollout at batch 1: 20 steps of the (1, 64, 64, 64) hidden
    map (the rollout's (T, B, h, w, C) buffer viewed (B, T, C, h, w)) + the (1, 32, 256, 256) base
    -> (1, 20, 2, 256, 256). "unfused": the engine's route before the op, the library's corner conv
    over the 20 maps (channels-last, in the dtype: 86 MB of fp16 corners) + fsd_decode."""
    dt, b, t, cin, c, k, h, s = DTYPES[dtype], 1, 20, 64, 32, 2, 64, 4
    g, mf = torch.Generator().manual_seed(11), torch.channels_last
    buf = torch.randn(t, b, h, h, cin, generator=g).to(dev, dt)
    hidden = buf.permute(1, 0, 4, 2, 3)  # (B, T, Cin, h, w), each map channels-last dense
    w3 = torch.randn(c, cin, 3, 3, generator=g, dtype=torch.float64) / (3 * cin ** 0.5)
    cw = fsd_corner_weight(w3, s).to(dev, dt).contiguous(memory_format=mf)
    base = torch.randn(b, c, h * s, h * s, generator=g).to(dev, dt).contiguous(memory_format=mf)
    w2, b2 = (torch.randn(k, c, generator=g) / 6).to(dev), torch.randn(k, generator=g).to(dev)

    def ours():
        _need_kernel("fsd_corner_decode", dev)
        return lambda: fsd_corner_decode(hidden, cw, base, w2, b2, s, backend="native")

    def unfused():
        _need_kernel("fsd_decode", dev)
        maps = buf.view(t * b, h, h, cin).permute(0, 3, 1, 2)  # channels-last, no copy

        def run():
            corners = torch.nn.functional.conv2d(maps, cw, padding=1)
            return fsd_decode(corners.view(t, b, *corners.shape[1:]).transpose(0, 1), base, w2, b2, s,
                              backend="native")
        return run

    nbytes, flops = KR.fsd_corner_decode_cost(b, t, cin, c, k, h, h, s, _elem(dtype))
    return Case("fsd_corner_decode", f"{t} steps of {cin}@{h}^2 hidden -> {s * s * c}@{h + 1}^2 "
                f"corners (not stored) + {c}@{h * s}^2 base -> {k} channels", nbytes, flops,
                (fsd_corner_decode_reference, (hidden, cw, base, w2, b2, s)),
                {"ours": ours, "unfused": unfused},
                tol={"fp32": 1e-3, "fp16": 3e-2, "bf16": 2e-1}[dtype])


def fsd_tapsum_fsd_reference(hidden, tw, base, w2, b2, s):
    """The FSD tail by tap sums in plain PyTorch: the 1x1 over every step's map, then the op's
    reference over the (B, T) maps."""
    b, t = hidden.shape[:2]
    sums = torch.nn.functional.conv2d(hidden.flatten(0, 1), tw)
    return fsd_tapsum_decode_reference(sums.unflatten(0, (b, t)), base, w2, b2, s)


def build_fsd_tapsum_decode(dtype: str, dev: torch.device) -> Case:
    """PriorMotion's whole FSD after the rollout at batch 1 by tap sums: 20 steps of the
    (1, 64, 64, 64) hidden map (the rollout's (T, B, h, w, C) buffer viewed (T*B, C, h, w)) ->
    the library's 1x1 to (20, 9*32, 64, 64) sums (channels-last, in the dtype: 47 MB in fp16) ->
    fsd_tapsum_decode over the (1, 32, 256, 256) base -> (1, 20, 2, 256, 256). "corners": the
    engine's other route, the library's 2x2 corner conv to (20, 512, 65, 65) + fsd_decode."""
    dt, b, t, cin, c, k, h, s = DTYPES[dtype], 1, 20, 64, 32, 2, 64, 4
    g, mf = torch.Generator().manual_seed(11), torch.channels_last
    buf = torch.randn(t, b, h, h, cin, generator=g).to(dev, dt)
    maps = buf.view(t * b, h, h, cin).permute(0, 3, 1, 2)  # channels-last, no copy
    w3 = torch.randn(c, cin, 3, 3, generator=g, dtype=torch.float64) / (3 * cin ** 0.5)
    tw = fsd_tapsum_weight(w3).to(dev, dt).contiguous(memory_format=mf)
    cw = fsd_corner_weight(w3, s).to(dev, dt).contiguous(memory_format=mf)
    base = torch.randn(b, c, h * s, h * s, generator=g).to(dev, dt).contiguous(memory_format=mf)
    w2, b2 = (torch.randn(k, c, generator=g) / 6).to(dev), torch.randn(k, generator=g).to(dev)
    by_sample = lambda x: x.view(t, b, *x.shape[1:]).transpose(0, 1)  # noqa: E731

    def ours():
        _need_kernel("fsd_tapsum_decode", dev)
        return lambda: fsd_tapsum_decode(by_sample(torch.nn.functional.conv2d(maps, tw)), base, w2,
                                         b2, s, backend="native")

    def corners():
        _need_kernel("fsd_decode", dev)
        return lambda: fsd_decode(by_sample(torch.nn.functional.conv2d(maps, cw, padding=1)), base,
                                  w2, b2, s, backend="native")

    nbytes, flops = KR.fsd_tapsum_decode_cost(b, t, cin, c, k, h, h, s, _elem(dtype))
    return Case("fsd_tapsum_decode", f"{t} steps of {cin}@{h}^2 hidden -> 1x1 -> {9 * c}@{h}^2 "
                f"tap sums + {c}@{h * s}^2 base -> {k} channels", nbytes, flops,
                (fsd_tapsum_fsd_reference, (maps.view(t, b, cin, h, h).transpose(0, 1), tw, base, w2, b2, s)),
                {"ours": ours, "corners": corners},
                tol={"fp32": 1e-3, "fp16": 3e-2, "bf16": 2e-1}[dtype])


def build_layer_norm_rows(dtype: str, dev: torch.device) -> Case:
    """TSA's LayerNorm at 256 x 256: 64 x 64 positions x 20 steps = 81,920 rows of 64 channels."""
    dt, rows, c = DTYPES[dtype], 4096 * 20, 64
    g = torch.Generator().manual_seed(5)
    x = torch.randn(rows, c, generator=g).to(dev, dt)
    w, b = (torch.rand(c, generator=g) + 0.5).to(dev, dt), torch.randn(c, generator=g).to(dev, dt)

    def ours():
        _need_kernel("layer_norm_rows", dev)
        return lambda: layer_norm_rows(x, w, b, 1e-5, backend="native")

    nbytes, flops = KR.layer_norm_rows_cost(rows, c, _elem(dtype))
    return Case("layer_norm_rows", f"TSA tokens {rows} x {c}", nbytes, flops,
                (layer_norm_rows_reference, (x, w, b, 1e-5)), {"ours": ours},
                tol=1e-5 if dtype == "fp32" else 1e-2)


# (N rows, C, hidden H) of PriorMotion's block tails at batch 1: TSA over 64 x 64 positions x 20
# steps, each Swin (SSA) block over the 64 x 64 positions
ATTENTION_MLP_SHAPES = {"attention_mlp_tsa": ("TSA", 4096 * 20, 64, 128),
                        "attention_mlp_swin": ("Swin (SSA) block", 4096, 64, 256)}


def attention_mlp_cost(n: int, c: int, h: int, elem: int) -> tuple[int, int]:
    """Reads x and attn and writes out once ((N, C) each), reads the weights and biases once (all in
    the dtype); 2 flops a multiply-add of the three GEMMs (proj C x C, fc1 C x H, fc2 H x C)."""
    weights = c * c + c + 2 * c + h * c + h + c * h + c
    return (3 * n * c + weights) * elem, 2 * n * (c * c + 2 * c * h)


def build_attention_mlp(key: str, dtype: str, dev: torch.device) -> Case:
    """The tail of PriorMotion's TSA / Swin blocks after the attention core: proj + residual +
    LayerNorm + fc1 + GELU + fc2 + residual over (N, C = 64) rows, the weights in the dtype."""
    block, n, c, h = ATTENTION_MLP_SHAPES[key]
    dt = DTYPES[dtype]
    g = torch.Generator().manual_seed(12)

    def r(*shape, scale=1.0, shift=0.0):
        return (torch.randn(*shape, generator=g) * scale + shift).to(dev, dt)

    x, attn = r(n, c), r(n, c)
    weights = (r(c, c, scale=c ** -0.5), r(c, scale=0.1), r(c, scale=0.1, shift=1.0),
               r(c, scale=0.1), r(h, c, scale=c ** -0.5), r(h, scale=0.1), r(c, h, scale=h ** -0.5),
               r(c, scale=0.1))

    def ours():
        _need_kernel("attention_mlp", dev)
        return lambda: attention_mlp(x, attn, *weights, 1e-5, backend="native")

    nbytes, flops = attention_mlp_cost(n, c, h, _elem(dtype))
    return Case(key, f"{block} tokens {n} x {c}, hidden {h}", nbytes, flops,
                (attention_mlp_reference, (x, attn, *weights, 1e-5)), {"ours": ours},
                tol={"fp32": 1e-4, "fp16": 2e-2, "bf16": 1e-1}[dtype])


# (B rows, N values, k) of PriorMotion's instance selection: the 64 best peak keys of the 64 x 64
# pattern cells a sample, at batch 1 and 8
STABLE_TOPK_SHAPES = {"stable_topk_b1": (1, 4096, 64), "stable_topk_b8": (8, 4096, 64)}


def stable_topk_cost(b: int, n: int, k: int) -> tuple[int, int]:
    """Reads x (B, N) float32 once, writes values (B, k) float32 and indices (B, k) int64; no
    FLOPs (comparisons only)."""
    return b * n * 4 + b * k * (4 + 8), 0


def stable_topk_eager(x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The composite as the engine ran it (models/rvpe.py select_instances), on x's device: a
    stable sort of all of -x, the first k indices, a gather."""
    idx = torch.sort(-x, dim=1, stable=True).indices[:, :k]
    return x.gather(1, idx), idx


def build_stable_topk(key: str, dtype: str, dev: torch.device) -> Case:
    """PriorMotion's instance selection: the k = 64 largest of each row's 4,096 keys (the peak
    scores of a random 64 x 64 score map in [0, 1), every other cell -1, as select_instances keys
    them), descending, ties by the lower index. float32 only."""
    import torch.nn.functional as F
    if dtype != "fp32":
        raise Unavailable("stable_topk is float32 only")
    b, n, k = STABLE_TOPK_SHAPES[key]
    side = math.isqrt(n)
    g = torch.Generator().manual_seed(13)
    score = torch.rand(b, side, side, generator=g)
    peak = score == F.max_pool2d(score[:, None], 3, stride=1, padding=1)[:, 0]
    x = torch.where(peak, score, torch.full_like(score, -1.0)).reshape(b, n).to(dev)

    def ours():
        _need_kernel("stable_topk", dev)
        return lambda: stable_topk(x, k, backend="native")

    nbytes, flops = stable_topk_cost(b, n, k)
    return Case(key, f"B={b}: top {k} of {n} peak keys ({int(peak.sum())} peaks)", nbytes, flops,
                (stable_topk_eager, (x, k)), {"ours": ours})


def build_lstm_final_state(dtype: str, dev: torch.device) -> Case:
    """PriorMotion's instance LSTM at batch 1: 64 instances x 20 steps, 15 inputs, 64 hidden;
    against the reference's step loop and torch's own nn.LSTM (cuDNN on CUDA, oneDNN on the CPU)."""
    if dtype != "fp32":
        raise Unavailable("lstm_final_state is float32 only")
    n, t, i, h = 64, 20, 15, 64
    g = torch.Generator().manual_seed(6)
    x = torch.randn(n, t, i, generator=g).to(dev)
    w = [((torch.rand(*s, generator=g) * 2 - 1) / h ** 0.5).to(dev)
         for s in [(4 * h, i), (4 * h, h), (4 * h,), (4 * h,)]]
    lstm = torch.nn.LSTM(i, h, batch_first=True).to(dev)
    with torch.no_grad():
        for p, v in zip([lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0], w):
            p.copy_(v)

    def ours():
        _need_kernel("lstm_final_state", dev)
        return lambda: lstm_final_state(x, *w, backend="native")

    def torch_lstm():
        def run():
            _, (hn, cn) = lstm(x)
            return hn[0], cn[0]
        return run

    nbytes, flops = KR.lstm_final_state_cost(n, t, i, h)
    return Case("lstm_final_state", f"{n} rows x {t} steps, I {i}, H {h}", nbytes, flops,
                (lstm_final_state_reference, (x, *w)), {"ours": ours, "torch_lstm": torch_lstm},
                tol=1e-5)


def _bundled_bev(dev: torch.device) -> torch.Tensor:
    """The bundled frame's (1, 5, 256, 256, 13) bool occupancy grid on the device."""
    sweeps, _ = load_sweeps()
    pts = [torch.from_numpy(s).to(dev) for s in sweeps]
    return voxel_scatter(pts, dtype=torch.bool, layout="bev")[None]


def build_occupancy_conv(dtype: str, dev: torch.device) -> Case:
    """MotionNet's conv_pre_1 (13 -> 32, 3x3, ReLU) on the bundled frame's 5 occupancy grids.
    The baseline is what the model does: the grid cast to the dtype, a channels-last conv2d
    (cuDNN / oneDNN) and a ReLU."""
    import torch.nn.functional as F
    dt, c = DTYPES[dtype], 32
    bev = _bundled_bev(dev)
    _, t, h, w, z = bev.shape
    g = torch.Generator().manual_seed(7)
    wt = (torch.randn(c, z, 3, 3, generator=g) / 6).to(dev)
    bias = (0.1 * torch.randn(c, generator=g)).to(dev)
    wd, bd = wt.to(dt), bias.to(dt)

    def dense(grid):
        x = grid.to(dt).view(t, h, w, z).permute(0, 3, 1, 2)  # channels-last (T, Z, H, W) view
        return F.conv2d(x, wd, bd, padding=1).relu()

    def ours():
        _need_kernel("occupancy_conv", dev)
        return lambda: occupancy_conv(bev, wt, bias, True, dt, backend="native")

    nnz = int(bev.sum())
    nbytes, flops = KR.occupancy_conv_cost(t, h, w, z, c, nnz, _elem(dtype))
    return Case("occupancy_conv", f"conv_pre_1 {z}->{c} 3x3, {t}x{h}x{w}, {nnz} set voxels",
                nbytes, flops, (dense, (bev,)), {"ours": ours},
                tol={"fp32": 1e-3, "fp16": 1e-2, "bf16": 5e-2}[dtype])


def build_occupancy_stem(dtype: str, dev: torch.device) -> Case:
    """MotionNet's conv_pre_1 + conv_pre_2 (13 -> 32 -> 32, ReLU after each) on the bundled frame.
    The baseline is what the model does: the grid cast to the dtype, two channels-last conv2d with
    ReLU; "unfused" is occupancy_conv, then the library conv (the engine's route before the op)."""
    import torch.nn.functional as F

    from priormotion_rt.ops.occupancy_stem import occupancy_stem_unfused
    dt, c = DTYPES[dtype], 32
    bev = _bundled_bev(dev)
    _, t, h, w, z = bev.shape
    g = torch.Generator().manual_seed(8)
    w1, b1 = (torch.randn(c, z, 3, 3, generator=g) / 6).to(dev), (0.1 * torch.randn(c, generator=g)).to(dev)
    w2, b2 = (torch.randn(c, c, 3, 3, generator=g) / 17).to(dev), (0.1 * torch.randn(c, generator=g)).to(dev)
    cl = torch.channels_last
    w1d, b1d = w1.to(dt).contiguous(memory_format=cl), b1.to(dt)
    w2d, b2d = w2.to(dt).contiguous(memory_format=cl), b2.to(dt)

    def dense(grid):
        x = grid.to(dt).view(t, h, w, z).permute(0, 3, 1, 2)  # channels-last (T, Z, H, W) view
        return F.conv2d(F.conv2d(x, w1d, b1d, padding=1).relu(), w2d, b2d, padding=1).relu()

    def ours():
        _need_kernel("occupancy_stem", dev)
        return lambda: occupancy_stem(bev, w1, b1, w2, b2, dt, backend="native")

    def unfused():
        _need_kernel("occupancy_conv", dev)
        return lambda: occupancy_stem_unfused(bev, w1, b1, w2, b2, dt)

    nnz = int(bev.sum())
    nbytes, flops = KR.occupancy_stem_cost(t, h, w, z, c, c, nnz, _elem(dtype))
    return Case("occupancy_stem", f"conv_pre_1+2 {z}->{c}->{c} 3x3, {t}x{h}x{w}, {nnz} set voxels",
                nbytes, flops, (dense, (bev,)), {"ours": ours, "unfused": unfused},
                tol={"fp32": 1e-3, "fp16": 1e-2, "bf16": 5e-2}[dtype])


def build_motion_heads(dtype: str, dev: torch.device) -> Case:
    """MotionNet's heads (32 -> 96 3x3 + ReLU, block-diagonal 96 -> 47 1x1) and post-processing at
    256 x 256. The baseline is what the model does in PyTorch: both conv2d in the dtype, the
    float32 casts and the reference post-processing; "unfused": the library convs, the casts and
    the native motion_postprocess (the engine's route before the op). Rows compare the increments
    and logits (a mask may flip at a threshold between sum orders)."""
    import torch.nn.functional as F

    from priormotion_rt.ops.motion_heads import _split, motion_heads_unfused
    dt, hw, classes, steps = DTYPES[dtype], 256, 5, 20
    g, cl = torch.Generator().manual_seed(9), torch.channels_last
    feats = torch.relu(torch.randn(1, 32, hw, hw, generator=g)).to(dev, dt).contiguous(memory_format=cl)
    cout = classes + 2 * steps + 2
    w1, b1 = (torch.randn(96, 32, 3, 3, generator=g) / 12).to(dev), (torch.randn(96, generator=g) / 4).to(dev)
    w2, b2 = (torch.randn(cout, 96, 1, 1, generator=g) / 8).to(dev), (torch.randn(cout, generator=g) / 4).to(dev)
    w1d, b1d = w1.to(dt).contiguous(memory_format=cl), b1.to(dt)
    w2d, b2d = w2.to(dt).contiguous(memory_format=cl), b2.to(dt)

    def dense(x):
        y = F.conv2d(torch.relu(F.conv2d(x, w1d, b1d, padding=1)), w2d, b2d).float()
        inc, cls, st = _split(y, classes)
        motion_postprocess_reference(inc, cls, st)
        return inc, cls, st

    def ours():
        _need_kernel("motion_heads", dev)
        return lambda: motion_heads(feats, w1, b1, w2, b2, classes, backend="native")[:3]

    def unfused():
        _need_kernel("motion_postprocess", dev)
        return lambda: motion_heads_unfused(feats, w1, b1, w2, b2, classes)[:3]

    nbytes, flops = KR.motion_heads_cost(1, 32, 96, cout, classes, steps, hw, hw, _elem(dtype))
    return Case("motion_heads", f"32->96 3x3 + 96->{cout} 1x1 + post-processing, {hw}x{hw}",
                nbytes, flops, (dense, (feats,)), {"ours": ours, "unfused": unfused},
                tol={"fp32": 1e-3, "fp16": 2e-2, "bf16": 1e-1}[dtype])


# (B, C_in, C_out, H, W, residual add) of the 3x3 convolutions conv3x3_fused targets at batch 1:
# MotionNet's conv8_1 (96 -> 32 at 256^2) and conv7_2 (64 -> 64 at 128^2), and DSpG's second
# 192-channel body convolution at 64^2 (with the residual add), all with ReLU; and two long-K
# MotionNet layers with few output tiles, where C_in is split over a cluster: conv5_1 (768 -> 256
# at 32^2, cuDNN 22-24 us on an H100) and conv6_1 (384 -> 128 at 64^2, 21 us); and the short
# layers where cuDNN does not go below 6-8 us whatever the FLOPs (H100, session 8): conv3_2 (= conv5_2's
# shape, 256 -> 256 at 32^2), conv4_2 (512 -> 512 at 16^2), conv6_2 (128 -> 128 at 64^2) and conv7_1
# (192 -> 64 at 128^2).
CONV3X3_SHAPES = {"conv3x3_conv8_1": (1, 96, 32, 256, 256, False),
                  "conv3x3_conv7_2": (1, 64, 64, 128, 128, False),
                  "conv3x3_dspg_body": (1, 192, 192, 64, 64, True),
                  "conv3x3_conv5_1": (1, 768, 256, 32, 32, False),
                  "conv3x3_conv6_1": (1, 384, 128, 64, 64, False),
                  "conv3x3_conv3_2": (1, 256, 256, 32, 32, False),
                  "conv3x3_conv4_2": (1, 512, 512, 16, 16, False),
                  "conv3x3_conv6_2": (1, 128, 128, 64, 64, False),
                  "conv3x3_conv7_1": (1, 192, 64, 128, 128, False)}


def conv3x3_cost(b: int, cin: int, cout: int, h: int, w: int, add: bool, elem: int) -> tuple[int, int]:
    """Reads x, the weight (and add) once, writes the output once; 2 flops a multiply-add."""
    return (b * h * w * (cin + cout * (2 if add else 1)) + 9 * cin * cout) * elem + 4 * cout, \
        2 * b * h * w * cout * 9 * cin


def conv3x3_library(x, wt, bias, add):
    """What the engines ran before: a channels-last conv2d in the dtype (cuDNN / oneDNN), + add,
    ReLU (the reference that torch_eager and torch_compile run)."""
    import torch.nn.functional as F
    y = F.conv2d(x, wt, bias.to(x.dtype), padding=1)
    return (y + add if add is not None else y).relu()


def build_conv3x3(key: str, dtype: str, dev: torch.device) -> Case:
    b, cin, cout, h, w, with_add = CONV3X3_SHAPES[key]
    dt, cl = DTYPES[dtype], torch.channels_last
    g = torch.Generator().manual_seed(14)
    x = torch.randn(b, cin, h, w, generator=g).to(dev, dt).contiguous(memory_format=cl)
    wt = (torch.randn(cout, cin, 3, 3, generator=g) / (3 * cin ** 0.5)).to(dev, dt).contiguous(memory_format=cl)
    bias = (0.1 * torch.randn(cout, generator=g)).to(dev)
    add = torch.randn(b, cout, h, w, generator=g).to(dev, dt).contiguous(memory_format=cl) if with_add else None

    def ours():
        _need_kernel("conv3x3_fused", dev)
        return lambda: conv3x3_fused(x, wt, bias, add, True, backend="native")

    def cudnn_fused():
        """What the engines' PackedConv runs where conv3x3_fused is off: cuDNN's fused conv + bias
        (+ add) + ReLU in one call. (torch_eager is F.conv2d, then the add and ReLU as more
        kernels: a weaker baseline than the engine's own.)"""
        if dev.type != "cuda" or dt == torch.float32:
            raise Unavailable("cuDNN's fused conv + bias + ReLU: the engines use it for CUDA fp16/bf16")
        bt = bias.to(dt)
        if add is not None:
            return lambda: torch.cudnn_convolution_add_relu(x, wt, add, 1.0, bt, (1, 1), (1, 1), (1, 1), 1)
        return lambda: torch.cudnn_convolution_relu(x, wt, bt, (1, 1), (1, 1), (1, 1), 1)

    nbytes, flops = conv3x3_cost(b, cin, cout, h, w, with_add, _elem(dtype))
    return Case(key, f"{cin}->{cout} 3x3 at {h}x{w}{' + residual' if with_add else ''}, ReLU",
                nbytes, flops, (conv3x3_library, (x, wt, bias, add)),
                {"ours": ours, "cudnn_fused": cudnn_fused},
                tol={"fp32": 2e-3, "fp16": 2e-2, "bf16": 1e-1}[dtype])


# (B, C_in, C_out, H, W, residual add) of 3x3 stride-1 layers the CPU engines run as
# conv3x3_winograd: MotionNet's conv1_2 (5 frames at 256^2) and conv2_2 (5 frames at 128^2), its
# merged heads' 32 -> 96 3x3 at 256^2, DSpG's second 192-channel body convolution at 64^2.
WINOGRAD_SHAPES = {"conv3x3_winograd_conv1_2": (5, 32, 32, 256, 256, False),
                   "conv3x3_winograd_conv2_2": (5, 64, 64, 128, 128, False),
                   "conv3x3_winograd_heads": (1, 32, 96, 256, 256, False),
                   "conv3x3_winograd_dspg_body": (1, 192, 192, 64, 64, True)}


def build_conv3x3_winograd(key: str, dtype: str, dev: torch.device) -> Case:
    """conv3x3_winograd against what the CPU engines ran before it: oneDNN's prepacked direct
    convolution with ReLU (and the add) as post-ops. FLOP/s count the direct convolution's
    multiplies (9 per tap and channel pair), so the op's rate above the FMA peak is its saving."""
    b, cin, cout, h, w, with_add = WINOGRAD_SHAPES[key]
    dt, cl = DTYPES[dtype], torch.channels_last
    g = torch.Generator().manual_seed(15)
    x = torch.randn(b, cin, h, w, generator=g).to(dev, dt).contiguous(memory_format=cl)
    wt = (torch.randn(cout, cin, 3, 3, generator=g) / (3 * cin ** 0.5)).to(dev, dt).contiguous(memory_format=cl)
    bias = (0.1 * torch.randn(cout, generator=g)).to(dev, dt)
    add = torch.randn(b, cout, h, w, generator=g).to(dev, dt).contiguous(memory_format=cl) if with_add else None

    def ours():
        _need_kernel("conv3x3_winograd", dev)
        u = conv3x3_winograd_weight(wt)
        return lambda: conv3x3_winograd(x, wt, bias, add, True, u, backend="native")

    def onednn_prepacked():
        if dev.type != "cpu" or not torch.backends.mkldnn.is_available():
            raise Unavailable("oneDNN's prepacked convolution: the CPU engines' direct route")
        pk = torch.ops.mkldnn._reorder_convolution_weight(wt, [1, 1], [1, 1], [1, 1], 1, list(x.shape))
        if add is None:
            return lambda: torch.ops.mkldnn._convolution_pointwise(
                x, pk, bias, [1, 1], [1, 1], [1, 1], 1, "relu", [], "")
        return lambda: torch.ops.mkldnn._convolution_pointwise.binary(
            x, add, pk, bias, [1, 1], [1, 1], [1, 1], 1, "add", None, "relu", [], "")

    nbytes, flops = conv3x3_cost(b, cin, cout, h, w, with_add, _elem(dtype))
    return Case(key, f"{b}x {cin}->{cout} 3x3 at {h}x{w}{' + residual' if with_add else ''}, ReLU",
                nbytes, flops, (conv3x3_library, (x, wt, bias, add)),
                {"ours": ours, "onednn_prepacked": onednn_prepacked},
                tol={"fp32": 2e-3, "fp16": 2e-2, "bf16": 1e-1}[dtype])


def build(key: str, dtype: str, dev: torch.device) -> Case:
    if key in WINOGRAD_SHAPES:
        return build_conv3x3_winograd(key, dtype, dev)
    if key in CONV3X3_SHAPES:
        return build_conv3x3(key, dtype, dev)
    if key in ("tsa", "ssa_shift0", "ssa_shift4", "pca"):
        return build_attention(key, dtype, dev)
    if key in ATTENTION_MLP_SHAPES:
        return build_attention_mlp(key, dtype, dev)
    if key in STABLE_TOPK_SHAPES:
        return build_stable_topk(key, dtype, dev)
    return globals()[f"build_{key}"](dtype, dev)
