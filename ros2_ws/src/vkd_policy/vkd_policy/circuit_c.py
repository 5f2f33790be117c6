"""The ``fused`` simulation's C kernels (``_circuit.c``) as a torch autograd function.

For CPU tensors in float32 or float64, ``fused.angle_circuit`` and ``fused.amplitude_circuit`` run
here: one C call for the forward pass and one for the adjoint backward pass, samples in tiles of
32 (amplitude-major) so that each gate is a vector loop over samples and a tile's states stay in
cache. The forward pass keeps the states the backward pass needs (3 x 2^n values per sample) when
a gradient is wanted. The kernels can share the tiles out over threads (``THREADS``; the weight
gradients are then summed in a fixed order: same threads, same numbers); one is the default.
The kernels' worker threads survive a fork: a forked child (a sweep's worker) starts its own.

Same circuit, same identities and the same results as the torch path in :mod:`vkd_policy.fused`
(tests compare both with each other and with PennyLane's ``lightning.qubit``); the torch path
remains for other devices and dtypes, where no C compiler is found, and with ``VKD_FUSED=torch``.

Built on first use with ``-O3 -march=native`` (:mod:`vkd_env.cbuild`; the cache key includes the
CPU's feature flags).
"""
from __future__ import annotations

import ctypes
import os
from pathlib import Path

import torch

from vkd_env import cbuild

SOURCE_BYTES = Path(__file__).with_name("_circuit.c").read_bytes()  # read at import (see vkd_env.raster)
# amplitude_raw: the amplitude circuit on raw features, normalised in the kernel (with the zero
# rule of vkd_policy.heads); for features that need no gradient (a frozen encoder's)
KINDS = {"angle": 0, "amplitude": 1, "amplitude_raw": 2}
SUFFIX = {torch.float32: "_f", torch.float64: "_d"}
_LIB: list = []  # [library or None], once per process
# Threads per call: the calling thread and worker threads that the kernels keep between calls
# (they spin for 0.3 ms after a task, then sleep). 1 by default: a sweep runs one job per core.
# ``vkd distill --threads N`` uses N in its training steps and torch one thread there: torch's idle
# OpenMP workers spin as well, and kernel threads competing with them made steps slower. Measured,
# training step at batch 256 with torch on one thread, one -> two kernel threads: angle 1.05 ->
# 0.74-0.80 ms, amplitude 1.18-1.43 -> 0.75 ms (a thread created per call instead: no gain).
# 0: torch.get_num_threads().
THREADS = 1


def library():
    """The loaded kernels, or None (no compiler, or ``VKD_FUSED=torch``)."""
    if os.environ.get("VKD_FUSED", "c") == "torch":
        return None
    if not _LIB:
        path = cbuild.build(SOURCE_BYTES, "vkd_circuit", ("-O3", "-march=native"))
        lib = ctypes.CDLL(str(path)) if path is not None else None
        if lib is not None:
            P, I = ctypes.c_void_p, ctypes.c_int
            for suffix in SUFFIX.values():
                fwd = getattr(lib, f"vkd_circuit_forward{suffix}")
                fwd.argtypes, fwd.restype = [I, I, I, P, P, P, P, I], I
                bwd = getattr(lib, f"vkd_circuit_backward{suffix}")
                bwd.argtypes, bwd.restype = [I, I, I, P, P, P, P, P, P, I], I
            lib.vkd_circuit_tile.argtypes, lib.vkd_circuit_tile.restype = [], I
        _LIB.append(lib)
    return _LIB[0]


def usable(inputs: torch.Tensor, weights: torch.Tensor) -> bool:
    return (inputs.device.type == "cpu" and weights.device.type == "cpu" and inputs.dtype in SUFFIX
            and weights.dtype == inputs.dtype and inputs.dim() == 2 and library() is not None)


# Buffers for the saved states, reused: a fresh 2-3 MB tensor per step cost page faults (the
# allocator hands big blocks back to the OS). A buffer returns here after its backward pass.
_FREE: list[torch.Tensor] = []


def _take_buffer(numel: int, dtype: torch.dtype) -> torch.Tensor:
    for i, buf in enumerate(_FREE):
        if buf.dtype == dtype and buf.numel() >= numel:
            return _FREE.pop(i)[:numel]
    if len(_FREE) > 4:
        _FREE.clear()
    return torch.empty(numel, dtype=dtype)


def _check(code: int, what: str) -> None:
    if code != 0:
        raise RuntimeError(f"the C circuit kernel failed in {what} (code {code}: "
                           f"{'out of memory' if code == -1 else 'unsupported qubit count'})")


class CircuitFunction(torch.autograd.Function):
    """<Z_q> [B, n] of the ``kind`` circuit; inputs are angles [B, n], states [B, 2^n] or (amplitude_raw)
    unnormalised features [B, 2^n]."""

    @staticmethod
    def forward(ctx, kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        lib = library()
        if kind == "amplitude_raw" and ctx.needs_input_grad[1]:
            raise ValueError("amplitude_raw computes no input gradient: normalise the features first (circuit_inputs)")
        inputs, weights = inputs.detach().contiguous(), weights.detach().contiguous()
        batch, n = inputs.shape[0], weights.shape[1]
        out = torch.empty(batch, n, dtype=inputs.dtype)
        # the states the backward pass needs, kept instead of recomputed (3 x 2^n values per sample)
        save = None
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            tile = lib.vkd_circuit_tile()
            save = _take_buffer(-(-batch // tile) * 3 * 2 ** n * tile, inputs.dtype)
        threads = THREADS or torch.get_num_threads()
        _check(getattr(lib, f"vkd_circuit_forward{SUFFIX[inputs.dtype]}")(
            KINDS[kind], n, batch, inputs.data_ptr(), weights.data_ptr(), out.data_ptr(),
            save.data_ptr() if save is not None else None, threads), "forward")
        ctx.kind, ctx.threads, ctx.released, ctx.lib = kind, threads, False, lib
        ctx.save_for_backward(inputs, weights, save if save is not None else torch.empty(0))
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        inputs, weights, save = ctx.saved_tensors
        n = weights.shape[1]
        grad_out = grad_out.to(inputs.dtype).contiguous()
        grad_w = torch.empty(weights.shape, dtype=torch.float64)
        grad_in = torch.empty_like(inputs) if ctx.needs_input_grad[1] else None
        _check(getattr(ctx.lib, f"vkd_circuit_backward{SUFFIX[inputs.dtype]}")(
            KINDS[ctx.kind], n, inputs.shape[0], inputs.data_ptr(), weights.data_ptr(), grad_out.data_ptr(),
            grad_w.data_ptr(), grad_in.data_ptr() if grad_in is not None else None,
            save.data_ptr() if save.numel() and not ctx.released else None, ctx.threads), "backward")
        if save.numel() and not ctx.released:
            ctx.released = True  # a second backward (retain_graph) recomputes the states instead
            _FREE.append(save)
        return None, grad_in, grad_w.to(weights.dtype) if ctx.needs_input_grad[2] else None


def circuit(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    return CircuitFunction.apply(kind, inputs, weights)
