"""The ``fused`` simulation's C kernels (``_circuit.c``) as a torch autograd function.

For CPU tensors in float32 or float64, ``fused.angle_circuit`` and ``fused.amplitude_circuit`` run
here: one C call for the forward pass and one for the adjoint backward pass, samples in tiles of
16 so that each gate is a vector loop and a tile's states stay in cache. Same circuit, same
identities and the same results as the torch path in :mod:`vkd_policy.fused` (tests compare both
with each other and with PennyLane's ``lightning.qubit``); the torch path remains for other
devices and dtypes, where no C compiler is found, and with ``VKD_FUSED=torch``.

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
KINDS = {"angle": 0, "amplitude": 1}
SUFFIX = {torch.float32: "_f", torch.float64: "_d"}
_LIB: list = []  # [library or None], once per process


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
                fwd.argtypes, fwd.restype = [I, I, I, P, P, P], I
                bwd = getattr(lib, f"vkd_circuit_backward{suffix}")
                bwd.argtypes, bwd.restype = [I, I, I, P, P, P, P, P], I
        _LIB.append(lib)
    return _LIB[0]


def usable(inputs: torch.Tensor, weights: torch.Tensor) -> bool:
    return (inputs.device.type == "cpu" and weights.device.type == "cpu" and inputs.dtype in SUFFIX
            and weights.dtype == inputs.dtype and inputs.dim() == 2 and library() is not None)


def _check(code: int, what: str) -> None:
    if code != 0:
        raise RuntimeError(f"the C circuit kernel failed in {what} (code {code}: "
                           f"{'out of memory' if code == -1 else 'unsupported qubit count'})")


class CircuitFunction(torch.autograd.Function):
    """<Z_q> [B, n] of the ``kind`` circuit; inputs are angles [B, n] or states [B, 2^n]."""

    @staticmethod
    def forward(ctx, kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        inputs, weights = inputs.detach().contiguous(), weights.detach().contiguous()
        n = weights.shape[1]
        out = torch.empty(inputs.shape[0], n, dtype=inputs.dtype)
        suffix = SUFFIX[inputs.dtype]
        _check(getattr(library(), f"vkd_circuit_forward{suffix}")(
            KINDS[kind], n, inputs.shape[0], inputs.data_ptr(), weights.data_ptr(), out.data_ptr()), "forward")
        ctx.kind = kind
        ctx.save_for_backward(inputs, weights)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        inputs, weights = ctx.saved_tensors
        n = weights.shape[1]
        grad_out = grad_out.to(inputs.dtype).contiguous()
        grad_w = torch.empty(weights.shape, dtype=torch.float64)
        grad_in = torch.empty_like(inputs) if ctx.needs_input_grad[1] else None
        suffix = SUFFIX[inputs.dtype]
        _check(getattr(library(), f"vkd_circuit_backward{suffix}")(
            KINDS[ctx.kind], n, inputs.shape[0], inputs.data_ptr(), weights.data_ptr(), grad_out.data_ptr(),
            grad_w.data_ptr(), grad_in.data_ptr() if grad_in is not None else None), "backward")
        return None, grad_in, grad_w.to(weights.dtype) if ctx.needs_input_grad[2] else None


def circuit(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    return CircuitFunction.apply(kind, inputs, weights)
