# SPDX-License-Identifier: Apache-2.0
"""Whole-frame CUDA graphs and pinned input staging for the Python runtime's CUDA path.

A PriorMotion frame is several hundred kernel and library launches; at batch 1 the host takes
longer to launch them than the GPU takes to run them. :class:`GraphedFrame` captures the frame of
one input shape once (after warm-up runs on a side stream that let cuDNN pick algorithms and the
caching allocator settle) and replays it: one launch per frame, on the caller's current stream.
(The C++ engine captures the MotionNet frame the same way: csrc/engine/cuda_graph.h.)

:class:`PinnedStaging` copies host point arrays into reusable page-locked buffers, so the
host-to-device copies are asynchronous DMAs on the current stream; an event recorded after them is
waited on before a buffer is overwritten.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch


class GraphedFrame:
    """fn(static_input) -> tuple of tensors, captured once for `example`'s shape and dtype.

    Calling it copies the new input into the static buffer, replays, and returns clones of the
    outputs (the graph's buffers are rewritten by every replay), or with copy=False the graph's
    buffers themselves (valid until the next call).
    """

    def __init__(self, fn: Callable[[torch.Tensor], Sequence[torch.Tensor]], example: torch.Tensor,
                 warmup: int = 2):
        self.input = torch.empty(example.shape, dtype=example.dtype, device=example.device)
        self.input.copy_(example)
        side = torch.cuda.Stream(example.device)
        side.wait_stream(torch.cuda.current_stream(example.device))
        with torch.cuda.stream(side):
            for _ in range(warmup):
                fn(self.input)
        side.synchronize()
        self.graph = torch.cuda.CUDAGraph()
        # thread_local: other threads of the process may keep launching work during the capture.
        with torch.cuda.graph(self.graph, capture_error_mode="thread_local"):
            self.outputs = tuple(fn(self.input))

    def __call__(self, x: torch.Tensor, copy: bool = True) -> tuple[torch.Tensor, ...]:
        self.input.copy_(x, non_blocking=True)
        self.graph.replay()
        return tuple(o.clone() for o in self.outputs) if copy else self.outputs


class PinnedStaging:
    """Host (numpy/CPU torch) point arrays -> device tensors through reusable pinned buffers."""

    def __init__(self, device: torch.device):
        self.device = device
        self.buffers: list[torch.Tensor] = []
        self.copied: torch.cuda.Event | None = None

    def to_device(self, arrays: Sequence) -> list:
        if self.copied is not None:
            self.copied.synchronize()  # the previous DMAs are done reading the buffers
        out = []
        for i, a in enumerate(arrays):
            if isinstance(a, torch.Tensor) and a.device.type == "cuda":
                out.append(a)
                continue
            t = torch.as_tensor(np.ascontiguousarray(a) if isinstance(a, np.ndarray) else a)
            if t.dtype != torch.float32 or t.dim() != 2:  # voxelize's own checks and rounding
                out.append(a)
                continue
            if i >= len(self.buffers):
                self.buffers.append(torch.empty(0, dtype=torch.float32).pin_memory())
            if self.buffers[i].numel() < t.numel():
                self.buffers[i] = torch.empty(max(t.numel(), 2 * self.buffers[i].numel()),
                                              dtype=torch.float32).pin_memory()
            host = self.buffers[i][:t.numel()].view(t.shape)
            host.copy_(t)
            out.append(host.to(self.device, non_blocking=True))
        self.copied = torch.cuda.Event()
        self.copied.record(torch.cuda.current_stream(self.device))
        return out
