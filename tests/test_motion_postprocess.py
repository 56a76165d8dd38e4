# SPDX-License-Identifier: Apache-2.0
"""motion_postprocess: native kernel vs the plain PyTorch reference, the conformance masks, bad input."""
import pytest
import torch

from conftest import DEVICES, ISA_CAPABILITIES, run_under_capability
from priormotion_rt.ops import motion_postprocess, motion_postprocess_reference

DTYPES = [torch.float64, torch.float32, torch.float16, torch.bfloat16]


def make(b=2, t=20, h=9, w=13, c=5, dtype=torch.float32, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    inc = (torch.randn(b, t, 2, h, w, generator=g) * (0.6 / max(t, 1))).to(dtype).to(device)
    cls = torch.randn(b, c, h, w, generator=g).to(dtype).to(device)
    st = torch.randn(b, 2, h, w, generator=g).to(dtype).to(device)
    return inc, cls, st


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(1, 20, 1, 1), (2, 20, 9, 13), (1, 1, 4, 4), (3, 7, 16, 5)])
def test_matches_reference_exactly(device, dtype, shape):
    b, t, h, w = shape
    inc, cls, st = make(b, t, h, w, dtype=dtype, device=device)
    disp, keep = motion_postprocess(inc, cls, st, 0.2, backend="native")
    rdisp, rkeep = motion_postprocess_reference(inc, cls, st, 0.2)
    assert disp.dtype == torch.float32 and keep.dtype == torch.bool
    assert torch.equal(keep, rkeep)
    assert torch.equal(disp, rdisp)  # same float64 sums, same rounding: bit-exact
    assert keep.any() or b * h * w < 4


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous_inputs(device):
    inc, cls, st = make(2, 20, 12, 10, device=device)
    inc_nc = inc.transpose(3, 4).contiguous().transpose(3, 4)  # same values, other strides
    cls_nc = cls.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # channels-last
    st_nc = torch.cat([st, st], dim=3)[..., : st.shape[3]]
    a = motion_postprocess(inc, cls, st, backend="native")
    b = motion_postprocess(inc_nc, cls_nc, st_nc, backend="native")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def _engine_layout(b, t, h, w, dtype, seed, pad=7):
    """Increments as the engines hand them over: a channel slice of one channels-last head output
    (per cell the 2T values contiguous, cell stride 2T + pad), logits slices of the same tensor."""
    g = torch.Generator().manual_seed(seed)
    c = 5 + 2 * t + 2 + pad
    y = torch.randn(b, c, h, w, generator=g).to(dtype).to(memory_format=torch.channels_last)
    y[:, 5:5 + 2 * t] *= 0.6 / t
    return y[:, 5:5 + 2 * t].unflatten(1, (t, 2)), y[:, :5], y[:, 5 + 2 * t:7 + 2 * t]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("layout", ["engine", "planar"])
@pytest.mark.parametrize("shape", [(1, 20, 5, 64), (2, 20, 3, 37), (1, 7, 4, 16), (1, 1, 2, 48)])
def test_vector_groups_match_reference_exactly(dtype, layout, shape):
    """Rows wide enough for the CPU kernel's 16-cell vector groups (plus scalar tails), in the
    engines' cell-major layout and the planar one, with NaN, inf and exact-threshold cells among
    the groups: the same bits as the reference."""
    b, t, h, w = shape
    inc, cls, st = _engine_layout(b, t, h, w, dtype, seed=w + t)
    if layout == "planar":
        inc, cls, st = inc.contiguous(), cls.contiguous(), st.contiguous()
    inc[0, t // 2, 0, 0, 3] = float("nan")
    inc[0, 0, 1, 1, 17 % w] = float("inf")
    inc[0, :, :, 1, 2] = 0.0
    inc[0, 0, 0, 1, 2] = 0.25  # |d| == threshold (exact in every dtype): not kept
    st[0, 1, 1, 2], st[0, 0, 1, 2] = 5.0, -5.0
    cls[0, 1, 1, 2], cls[0, 0, 1, 2] = 5.0, -5.0
    disp, keep = motion_postprocess(inc, cls, st, 0.25, backend="native")
    rdisp, rkeep = motion_postprocess_reference(inc, cls, st, 0.25)
    assert torch.equal(keep, rkeep) and torch.equal(disp, rdisp)
    assert not keep[0, 0, 3] and not keep[0, 1, 2] and keep.any()


@pytest.mark.parametrize("capability", ISA_CAPABILITIES)
def test_every_vector_width_matches_reference_exactly(capability):
    """The scalar cells, the AVX2 (4 float64 lanes) and AVX-512 (8) groups, picked by
    ATEN_CPU_CAPABILITY: every vector-group case and the crafted cells, the reference's bits."""
    run_under_capability(capability, """
        import itertools, torch
        import test_motion_postprocess as t
        shapes = [(1, 20, 5, 64), (2, 20, 3, 37), (1, 7, 4, 16), (1, 1, 2, 48)]
        for dtype, layout, shape in itertools.product(t.DTYPES, ["engine", "planar"], shapes):
            t.test_vector_groups_match_reference_exactly(dtype, layout, shape)
        t.test_rules_on_crafted_cells()
        print("ok")
    """)


def test_rules_on_crafted_cells():
    # Cell 0 kept; 1 static; 2 background; 3 |d| == 0.2 exactly -> not kept (<= threshold masks);
    # 4 tie in state logits -> argmax 0 = static; 5 NaN class logit at index 0 -> background.
    inc = torch.zeros(1, 20, 2, 1, 6, dtype=torch.float64)
    inc[0, :, 0, 0, :] = 0.05  # 1.0 m after 20 steps
    inc[0, :, 0, 0, 3] = 0.0
    inc[0, 0, 0, 0, 3] = 0.2
    cls = torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64).view(1, 5, 1, 1).repeat(1, 1, 1, 6)
    st = torch.tensor([0.0, 1.0], dtype=torch.float64).view(1, 2, 1, 1).repeat(1, 1, 1, 6)
    st[0, :, 0, 1] = torch.tensor([1.0, 0.0])
    cls[0, 0, 0, 2] = 5.0
    st[0, :, 0, 4] = 3.0
    cls[0, 0, 0, 5] = float("nan")
    disp, keep = motion_postprocess(inc, cls, st, 0.2, backend="native")
    assert keep[0, 0].tolist() == [True, False, False, False, False, False]
    assert torch.equal(keep, motion_postprocess_reference(inc, cls, st, 0.2)[1])
    assert disp[0, -1, 0, 0, 0].item() == pytest.approx(1.0)
    assert (disp[0, :, :, 0, 1:] == 0).all()


def test_empty_inputs():
    inc, cls, st = make(0, 20, 4, 4)
    disp, keep = motion_postprocess(inc, cls, st, backend="native")
    assert disp.shape == (0, 20, 2, 4, 4) and keep.shape == (0, 4, 4)
    inc, cls, st = make(1, 20, 0, 4)
    disp, keep = motion_postprocess(inc, cls, st, backend="native")
    assert disp.shape == (1, 20, 2, 0, 4)


def test_official_logits_argmax_rules(conformance):
    """With every cell moving 1 m, keep_mask is the two argmax rules alone: a superset of the
    official mask (which adds the 0.2 m rule) that agrees with it wherever the official cell moved."""
    d = conformance
    cls = torch.from_numpy(d["cls_logits"])
    st = torch.from_numpy(d["state_logits"])
    inc = torch.zeros(2, 1, 2, 256, 256)
    inc[:, :, 0] = 1.0
    _, keep = motion_postprocess(inc, cls, st, 0.2, backend="native")
    ref_keep = torch.from_numpy(d["keep_mask"])
    margin = (st[:, 1] - st[:, 0]).abs() < 1e-4  # cells whose state decision is within rounding
    assert not (ref_keep & ~keep & ~margin).any()
    moved = torch.from_numpy(d["disp_post"])[:, -1].norm(dim=1) > 0.2
    assert torch.equal(ref_keep, moved)


def test_opcheck():
    for dtype in (torch.float32, torch.bfloat16):
        inc, cls, st = make(2, 20, 5, 7, dtype=dtype)
        torch.library.opcheck(torch.ops.priormotion.motion_postprocess, (inc, cls, st, 0.2))
    inc, cls, st = make(1, 3, 4, 4)
    torch.library.opcheck(torch.ops.priormotion.motion_postprocess, (inc, cls, st, 0.5))


def test_works_under_compile():
    inc, cls, st = make(1, 20, 8, 8)
    f = torch.compile(lambda a, b, c: torch.ops.priormotion.motion_postprocess(a, b, c, 0.2),
                      fullgraph=True, backend="eager")
    out = f(inc, cls, st)
    ref = motion_postprocess_reference(inc, cls, st)
    assert torch.equal(out[0], ref[0]) and torch.equal(out[1], ref[1])


@pytest.mark.parametrize("bad, match", [
    (lambda i, c, s: (i[0], c, s), r"increments must be \(B, T, 2, H, W\)"),
    (lambda i, c, s: (i[:, :, :1], c, s), r"increments must be \(B, T, 2, H, W\)"),
    (lambda i, c, s: (i[:, :0], c, s), r"increments must be \(B, T, 2, H, W\) with T >= 1"),
    (lambda i, c, s: (i.int(), c, s), r"increments must be float64, float32"),
    (lambda i, c, s: (i, c[:, :1], s), r"class_logits must be \(B, C>=2, H, W\)"),
    (lambda i, c, s: (i, c[..., :3], s), r"class_logits must be \(B, C>=2, H, W\)"),
    (lambda i, c, s: (i, c, s[:, :1]), r"state_logits must be \(B, 2, H, W\)"),
    (lambda i, c, s: (i, c, s[:1]), r"state_logits must be \(B, 2, H, W\)"),
    (lambda i, c, s: (i, c.half(), s), r"must share one dtype"),
])
def test_bad_inputs(bad, match):
    args = bad(*make(2, 20, 4, 4))
    with pytest.raises(RuntimeError, match=match):
        motion_postprocess(*args, backend="native")


@pytest.mark.parametrize("thr", [float("nan"), float("inf"), -1.0])
def test_bad_threshold(thr):
    with pytest.raises(RuntimeError, match="threshold must be finite and >= 0"):
        motion_postprocess(*make(1, 2, 2, 2), threshold=thr, backend="native")


def test_bad_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        motion_postprocess(*make(1, 2, 2, 2), backend="fast")


def test_exports_with_torch_export():
    """Ops are traceable by torch.export (fake implementations give the output shapes)."""
    class Post(torch.nn.Module):
        def forward(self, inc, cls, st):
            return torch.ops.priormotion.motion_postprocess(inc, cls, st, 0.2)

    args = make(1, 20, 8, 8)
    ep = torch.export.export(Post(), args)
    out, ref = ep.module()(*args), motion_postprocess_reference(*args)
    assert torch.equal(out[0], ref[0]) and torch.equal(out[1], ref[1])
