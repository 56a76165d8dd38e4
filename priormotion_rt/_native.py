# SPDX-License-Identifier: Apache-2.0
"""Loads the compiled extension once. A missing or ABI-broken build gives one clear error on use,
instead of a crash at ``import priormotion_rt``."""
from __future__ import annotations

import warnings

import torch

try:
    from priormotion_rt import _C  # noqa: F401  (loading it registers torch.ops.priormotion.*)
    IMPORT_ERROR: Exception | None = None
except Exception as e:  # ImportError, or OSError for an undefined symbol after a torch upgrade
    _C = None
    IMPORT_ERROR = e

BACKENDS = ("auto", "native", "reference")


def available() -> bool:
    return _C is not None


def build_info() -> dict:
    if _C is None:
        return {"native": False, "error": f"{type(IMPORT_ERROR).__name__}: {IMPORT_ERROR}"}
    return {"native": True, **_C.build_info()}


def require() -> None:
    if _C is None:
        raise ImportError(
            "priormotion_rt._C (the native extension) could not be loaded: "
            f"{type(IMPORT_ERROR).__name__}: {IMPORT_ERROR}. Rebuild it against the installed torch "
            f"({torch.__version__}) with `pip install --no-build-isolation -e .`, or pass "
            "backend='reference' for the plain PyTorch implementation.")


def _registered(key: str) -> frozenset[str]:
    if _C is None:
        return frozenset()
    return frozenset(n.split("::", 1)[1] for n in torch._C._dispatch_get_registrations_for_dispatch_key(key)
                     if n.startswith("priormotion::"))


# Read once at import (the extension registers everything when it loads). NB: a plain set lookup
# keeps use_native traceable by Dynamo, which cannot trace the dispatcher query itself.
KERNELS = {"cpu": _registered("CPU"), "cuda": _registered("CUDA")}


def has_kernel(op: str, device: torch.device | str) -> bool:
    """Whether the loaded extension registered a kernel of `op` for this device type. Per op, not
    per build: a CUDA build can still lack the CUDA kernel of one op."""
    return op in KERNELS.get(torch.device(device).type, ())


_warned: set[str] = set()


def use_native(backend: str, op: str, device: torch.device) -> bool:
    """Decide native vs reference. 'auto' falls back to the reference with a one-time warning."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "reference":
        return False
    if backend == "native":
        require()
        if not has_kernel(op, device):
            raise RuntimeError(f"{op}: the extension has no {device.type} kernel for this op "
                               f"(build info: {build_info()})")
        return True
    if has_kernel(op, device):
        return True
    key = f"{op}:{device.type}"
    if key not in _warned:
        _warned.add(key)
        why = "the extension is not loaded" if _C is None else f"no {device.type} kernel was built"
        warnings.warn(f"{op}: {why}; using the plain PyTorch reference", RuntimeWarning, stacklevel=3)
    return False


HOST_MALLOC_MODES = ("retain", "system")


def host_malloc(mode: str | None = None, apply: bool = True) -> str:
    """Apply a host-allocator mode for CPU frames and return the process's state.

    retain: glibc's malloc keeps freed blocks in the process (no per-block mmap, 1 GiB of freed heap
        top kept), so that a frame's 50-120 MB of intermediates are not page-faulted back in every
        frame (csrc/engine/host_malloc.h; -25% on a MotionNet bf16 frame, 2 cores). Process-wide
        and not undone; the process's memory stays at the peak it reached, as with a caching
        allocator.
    system: leave the process's malloc as it is.
    None: $PRIORMOTION_HOST_MALLOC, else retain.
    apply=False only checks the mode.
    """
    import os
    mode = mode if mode is not None else os.environ.get("PRIORMOTION_HOST_MALLOC", "retain")
    if mode not in HOST_MALLOC_MODES:
        raise ValueError(f"host_malloc must be one of {HOST_MALLOC_MODES} (or "
                         f"$PRIORMOTION_HOST_MALLOC), got {mode!r}")
    if _C is None:
        return "system (no native extension)"
    if mode == "retain" and apply:
        _C.retain_host_memory()
    return _C.host_malloc_state()
