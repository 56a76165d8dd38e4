# SPDX-License-Identifier: Apache-2.0
"""Which order ATen's CUDA mean sums 4 values of a short last dimension in (one GPU call).

engine/instance_inputs_cuda.cu computes RVpE's means of 2 x 2 cells in one pass; to give ATen's
bits it must add the 4 cells in ATen's order. Every order of adding 4 float32 values pairwise (18
ways to pick two operands at a time) is evaluated here, and the share of ATen's means (of a
contiguous (N, 4) tensor, and of the engine's permuted gather view) each one equals is printed,
best first. Usage: python tools/gpu_reduce_order.py [--n 200000]
"""
import argparse
import itertools

import torch


def orders(leaves):
    """Every way to add the leaves two at a time: a list of nested (a, b) tuples."""
    if len(leaves) == 1:
        return [leaves[0]]
    out = []
    for i, j in itertools.combinations(range(len(leaves)), 2):
        rest = [x for k, x in enumerate(leaves) if k not in (i, j)]
        out += orders(rest + [(leaves[i], leaves[j])])
    return out


def evaluate(tree, x):
    if isinstance(tree, int):
        return x[..., tree]
    return evaluate(tree[0], x) + evaluate(tree[1], x)  # float32 CUDA adds, each rounded


def name(tree):
    return f"x{tree}" if isinstance(tree, int) else f"({name(tree[0])} + {name(tree[1])})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200000)
    args = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(args.n, 4, generator=g) * 20).cuda()
    # The engine's layout: a gather's (b, T, 2, N, 4) output viewed (b, N, T, 4, 2), mean over 4.
    flat = x.reshape(1, 20, 2, -1, 4)
    perm = flat.permute(0, 3, 1, 4, 2)
    cases = {"contiguous (N, 4)": (x.mean(-1), x),
             "permuted (b, N, T, 4, 2)": (perm.mean(3), perm.movedim(3, -1))}
    trees = {name(t): t for t in orders([0, 1, 2, 3])}  # (duplicates by commutation merge by name)
    for label, (mean, values) in cases.items():
        shares = sorted(((torch.eq(evaluate(t, values) * 0.25, mean).double().mean().item(), n)
                         for n, t in trees.items()), reverse=True)
        print(f"== {label}: {len(trees)} orders, share of ATen's means equal to each (best first)")
        for share, n in shares[:6]:
            print(f"  {share:.6f}  {n}")


if __name__ == "__main__":
    main()
