# SPDX-License-Identifier: Apache-2.0
"""attention_mlp (proj + residual + LayerNorm + MLP + residual): the CPU op against its reference
bit for bit, the CUDA kernel against float64 (within twice the reference's own error in each dtype,
plus a small slack), the fallbacks (float32, other shapes, non-contiguous or misaligned rows), NaN
rows, a CUDA graph, the schema, opcheck and bad input. The reference's own tests run without the
op."""
import pytest
import torch
import torch.nn.functional as F

from priormotion_rt import _native
from priormotion_rt.ops import attention_mlp, attention_mlp_reference

from conftest import DEVICES, capture_cuda_graph

needs_op = pytest.mark.skipif(not _native.available()
                              or not hasattr(torch.ops.priormotion, "attention_mlp"),
                              reason="extension without attention_mlp (priormotion::attention_mlp "
                                     "is not registered: rebuild it with csrc/ops/attention_mlp)")

# Max |out - float64| relative to max |float64| (outputs O(1)): the bar is 2 x the reference's own
# error in the dtype plus this slack (about one rounding of the output).
SLACK = {torch.float32: 1e-6, torch.bfloat16: 8e-3, torch.float16: 1e-3}
WEIGHTS = ("proj_weight", "proj_bias", "norm_weight", "norm_bias", "fc1_weight", "fc1_bias",
           "fc2_weight", "fc2_bias")
SCHEMA = ("priormotion::attention_mlp(Tensor x, Tensor attn, Tensor proj_weight, Tensor proj_bias, "
          "Tensor norm_weight, Tensor norm_bias, Tensor fc1_weight, Tensor fc1_bias, "
          "Tensor fc2_weight, Tensor fc2_bias, float eps) -> Tensor")


def _case(n, c, h, seed=0):
    """x, attn, then the 8 weights (WEIGHTS' order), float64 on the CPU; the linear weights scaled
    like nn.Linear's init (outputs about as large as the inputs), the LayerNorm weight ~ 1."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    return [r(n, c), r(n, c),
            r(c, c) * c ** -0.5, 0.1 * r(c),   # proj
            1 + 0.1 * r(c), 0.1 * r(c),        # norm
            r(h, c) * c ** -0.5, 0.1 * r(h),   # fc1
            r(c, h) * h ** -0.5, 0.1 * r(c)]   # fc2


def _to(args, device, dtype):
    return [a.to(device, dtype) for a in args]


def _truth(x, attn, pw, pb, nw, nb, w1, b1, w2, b2, eps=1e-5):
    """The composite in float64 throughout (the LayerNorm too), of the inputs as given."""
    x, attn, pw, pb, nw, nb, w1, b1, w2, b2 = (t.double() for t in (x, attn, pw, pb, nw, nb, w1,
                                                                   b1, w2, b2))
    y = x + F.linear(attn, pw, pb)
    h = F.gelu(F.linear(F.layer_norm(y, (y.shape[-1],), nw, nb, eps), w1, b1))
    return y + F.linear(h, w2, b2)


def _err(out, truth):
    return ((out.double() - truth.double()).abs().max() / truth.double().abs().max()).item()


def _check_close(out, args):
    """out within twice the dtype reference's own error against float64 (plus the slack)."""
    truth = _truth(*args)
    ref = attention_mlp_reference(*args)
    err, ref_err = _err(out, truth), _err(ref, truth)
    assert err <= 2 * ref_err + SLACK[out.dtype], (err, ref_err)


# ------------------------------------------------------------------------------------------------
# The reference (no native op needed)

def test_reference_is_the_pre_norm_block_tail():
    """The reference is what a pre-norm transformer block does after its attention core, written
    with nn modules (float32: the LayerNorm's float32 math is then nn.LayerNorm's)."""
    c, h = 64, 128
    x, attn, pw, pb, nw, nb, w1, b1, w2, b2 = _to(_case(23, c, h, seed=1), "cpu", torch.float32)
    proj, norm = torch.nn.Linear(c, c), torch.nn.LayerNorm(c, eps=1e-5)
    fc1, fc2 = torch.nn.Linear(c, h), torch.nn.Linear(h, c)
    with torch.no_grad():
        for m, w, b in ((proj, pw, pb), (norm, nw, nb), (fc1, w1, b1), (fc2, w2, b2)):
            m.weight.copy_(w)
            m.bias.copy_(b)
        y = x + proj(attn)
        want = y + fc2(torch.nn.GELU()(fc1(norm(y))))
    got = attention_mlp_reference(x, attn, pw, pb, nw, nb, w1, b1, w2, b2, 1e-5)
    assert got.shape == (23, c) and got.dtype == torch.float32 and got.is_contiguous()
    assert torch.equal(got, want)


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.bfloat16, 3e-2),
                                        (torch.float16, 4e-3)])
def test_reference_against_float64(dtype, tol):
    args = _to(_case(300, 64, 256, seed=2), "cpu", dtype)
    out = attention_mlp_reference(*args)
    assert out.dtype == dtype and out.shape == (300, 64)
    assert _err(out, _truth(*args)) <= tol


def test_wrapper_backends():
    args = _to(_case(7, 64, 128, seed=3), "cpu", torch.float32)
    assert torch.equal(attention_mlp(*args, 1e-5, backend="reference"),
                       attention_mlp_reference(*args, 1e-5))
    wide = _case(7, 64, 128, seed=3)  # float64: no kernel dtype, "auto" takes the reference
    assert torch.equal(attention_mlp(*wide), attention_mlp_reference(*wide))
    with pytest.raises(ValueError, match="backend must be"):
        attention_mlp(*args, backend="fast")


# ------------------------------------------------------------------------------------------------
# The op

@needs_op
def test_registered_with_the_schema():
    assert str(torch.ops.priormotion.attention_mlp.default._schema) == SCHEMA
    assert _native.has_kernel("attention_mlp", "cpu")


@needs_op
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("n, c, h", [(0, 64, 128), (1, 64, 128), (37, 64, 128), (300, 64, 256),
                                     (50, 32, 96)])
def test_cpu_equals_the_reference(dtype, n, c, h):
    """On the CPU the op is the composite in C++ with the same ATen ops: the same bits."""
    args = _to(_case(n, c, h, seed=n + h), "cpu", dtype)
    out = attention_mlp(*args, 1e-5, backend="native")
    assert out.shape == (n, c) and out.dtype == dtype and out.is_contiguous()
    assert torch.equal(out, attention_mlp_reference(*args, 1e-5))


@needs_op
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("n, c, h", [
    (1, 64, 128), (15, 64, 128), (16, 64, 128), (17, 64, 256),  # partial and whole 16-row tiles
    (4096, 64, 256),    # a Swin (SSA) block at batch 1
    (81920, 64, 128),   # TSA
    (50, 32, 96),       # C != 64: the composite
    (33, 64, 96),       # H not a multiple of 64: the composite
])
def test_cuda_matches_float64(dtype, n, c, h):
    args = _to(_case(n, c, h, seed=n + h), "cuda", dtype)
    out = attention_mlp(*args, 1e-5, backend="native")
    assert out.shape == (n, c) and out.dtype == dtype and out.is_contiguous()
    assert out.device.type == "cuda"
    _check_close(out, args)


@needs_op
@pytest.mark.cuda
@pytest.mark.parametrize("n, c, h", [(37, 64, 128), (4096, 64, 256), (50, 32, 96)])
def test_cuda_float32_is_the_composite(n, c, h):
    args = _to(_case(n, c, h, seed=4), "cuda", torch.float32)
    out = attention_mlp(*args, 1e-5, backend="native")
    assert out.dtype == torch.float32 and out.shape == (n, c)
    assert _err(out, attention_mlp_reference(*args, 1e-5)) <= 1e-5


def _strided(t, layout, which, name):
    """t (N, C) re-laid: a column slice of a wider tensor, or contiguous but one element off a
    16-byte boundary; only the tensor named `which` is changed."""
    if name != which:
        return t
    n, c = t.shape
    if layout == "column_slice":
        out = torch.empty(n, 2 * c, dtype=t.dtype, device=t.device)[:, :c]
    else:
        out = torch.empty(n * c + 1, dtype=t.dtype, device=t.device)[1:].view(n, c)
    out.copy_(t)
    return out


@needs_op
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("layout", ["column_slice", "misaligned"])
@pytest.mark.parametrize("which", ["x", "attn"])
def test_strided_or_misaligned_rows(device, layout, which):
    """Rows the kernel cannot load as 16-byte vectors (the op falls back or copies): the right
    result all the same."""
    dtype = torch.float16 if device == "cuda" else torch.bfloat16
    args = _to(_case(40, 64, 128, seed=5), device, dtype)
    x, attn = (_strided(t, layout, which, nm) for t, nm in zip(args[:2], ("x", "attn")))
    out = attention_mlp(x, attn, *args[2:], backend="native")
    assert out.shape == (40, 64) and out.is_contiguous()
    if device == "cpu":
        assert torch.equal(out, attention_mlp_reference(x, attn, *args[2:]))
    else:
        _check_close(out, args)


@needs_op
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("where", ["x", "attn"])
@pytest.mark.parametrize("row", [0, 5, 15, 16, 36])
def test_nan_stays_in_its_row(device, dtype, where, row):
    """A NaN in row i of x (or attn) makes row i's output NaN (through its LayerNorm) and no other
    row's: rows share a warp tile in the kernel, never values."""
    args = _to(_case(37, 64, 128, seed=6), device, dtype)
    args[0 if where == "x" else 1][row, 11] = float("nan")
    out = attention_mlp(*args, backend="native").cpu()
    assert out[row].isnan().any()
    others = torch.cat([out[:row], out[row + 1:]])
    assert others.isfinite().all()


@needs_op
@pytest.mark.parametrize("device", DEVICES)
def test_empty(device):
    dtype = torch.float16 if device == "cuda" else torch.float32
    args = _to(_case(0, 64, 256), device, dtype)
    out = attention_mlp(*args, backend="native")
    assert out.shape == (0, 64) and out.dtype == dtype and out.device.type == device


@needs_op
@pytest.mark.cuda
@pytest.mark.parametrize("n, c, h", [(4096, 64, 256), (50, 32, 96)])
def test_cuda_graph_replay_equals_eager(n, c, h):
    """Captured once, replayed on new inputs: the eager call's bits (kernel and composite)."""
    args = _to(_case(n, c, h, seed=7), "cuda", torch.float16)
    run = lambda: attention_mlp(*args, backend="native")  # noqa: E731
    g, out = capture_cuda_graph(run)
    for seed in (8, 9):
        new = _to(_case(n, c, h, seed=seed), "cuda", torch.float16)
        args[0].copy_(new[0])
        args[1].copy_(new[1])
        g.replay()
        torch.cuda.synchronize()
        assert torch.equal(out, run())


@needs_op
@pytest.mark.parametrize("device", DEVICES)
def test_opcheck(device):
    n, c, h, dtype = ((16, 64, 128, torch.float16) if device == "cuda"
                      else (5, 16, 32, torch.float32))
    args = _to(_case(n, c, h, seed=10), device, dtype)
    torch.library.opcheck(torch.ops.priormotion.attention_mlp.default, (*args, 1e-5))


def _bad_shape(t):
    return t[:, :-1] if t.dim() == 2 else t[:-1]  # a 2-D weight loses a column: H stays fc1's rows


@needs_op
@pytest.mark.parametrize("index", range(2, 10), ids=WEIGHTS)
def test_bad_weight_shape_names_the_weight(index):
    args = _to(_case(4, 64, 128), "cpu", torch.float32)
    args[index] = _bad_shape(args[index])
    with pytest.raises(RuntimeError, match=rf"\b{WEIGHTS[index - 2]} must"):
        attention_mlp(*args, backend="native")


def _replace(i, f):
    return lambda a: [f(t) if j == i else t for j, t in enumerate(a)]


@needs_op
@pytest.mark.parametrize("make, eps, match", [
    (_replace(0, lambda t: t[None]), 1e-5, "x must"),                        # 3-D x
    (_replace(0, lambda t: t[0]), 1e-5, "x must"),                           # 1-D x
    (lambda a: [a[0][:, :0], a[1][:, :0], *a[2:]], 1e-5, "x must"),          # C = 0
    (lambda a: [t.double() for t in a], 1e-5, "x must"),                     # float64
    (_replace(1, lambda t: t[:-1]), 1e-5, "attn must"),                      # attn (N - 1, C)
    (_replace(1, lambda t: t[:, :-1]), 1e-5, "attn must"),                   # attn (N, C - 1)
    (_replace(1, lambda t: t.bfloat16()), 1e-5, "attn must"),                # attn's dtype
    (_replace(2, lambda t: t.double()), 1e-5, "proj_weight must"),           # a weight's dtype
    (_replace(4, lambda t: t.bfloat16()), 1e-5, "norm_weight must"),
    (_replace(9, lambda t: t.half()), 1e-5, "fc2_bias must"),
    (lambda a: a, -1e-3, "eps must"),
    (lambda a: a, float("nan"), "eps must"),
    (lambda a: a, float("inf"), "eps must"),
], ids=["x_3d", "x_1d", "x_c0", "x_float64", "attn_rows", "attn_cols", "attn_dtype",
        "proj_weight_dtype", "norm_weight_dtype", "fc2_bias_dtype", "eps_negative", "eps_nan",
        "eps_inf"])
def test_bad_inputs(make, eps, match):
    args = make(_to(_case(4, 64, 128), "cpu", torch.float32))
    with pytest.raises(RuntimeError, match=match):
        attention_mlp(*args, eps, backend="native")


@needs_op
def test_float32_weights_with_a_bfloat16_x_are_refused():
    """Unlike layer_norm_rows, every weight must be in x's dtype (the engine stores them so)."""
    args = _to(_case(4, 64, 128), "cpu", torch.bfloat16)
    args[4] = args[4].float()
    with pytest.raises(RuntimeError, match="norm_weight must"):
        attention_mlp(*args, backend="native")


@needs_op
@pytest.mark.cuda
def test_weight_on_another_device_is_refused():
    args = _to(_case(4, 64, 128), "cuda", torch.float16)
    args[6] = args[6].cpu()
    with pytest.raises(RuntimeError, match="fc1_weight must"):
        attention_mlp(*args, backend="native")
