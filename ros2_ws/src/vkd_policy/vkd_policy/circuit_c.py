"""The ``fused`` simulation's C kernels (``_circuit.c``) as a torch autograd function.

For CPU tensors in float32 or float64, ``fused.angle_circuit`` and ``fused.amplitude_circuit`` run
here: one C call for the forward pass and one for the adjoint backward pass, samples in tiles of
32 (amplitude-major) so that each gate is a vector loop over samples and a tile's states stay in
cache. The forward pass keeps the states the backward pass needs (3 x 2^n values per sample) when
a gradient is wanted. The kernels can share the tiles out over threads (``THREADS``; the weight
gradients are then summed in a fixed order: same threads, same numbers); one is the default.
The kernels' worker threads survive a fork: ``pthread_atfork`` handlers in ``_circuit.c`` make a fork
wait for a call inside the worker pool to finish and give the child fresh locks and no workers (a
forked child, a sweep's worker, starts its own); ``os.register_at_fork`` does the same for the Python
side's lock and buffer pool.

Every call is checked here, in Python, before a pointer goes to C (:func:`check_arguments`: kind,
shapes, dtypes, devices, sizes; then dense contiguous copies where needed): a mistake raises
:class:`CircuitArgumentError`, a ValueError saying what was expected and what came, never a read or
write past a tensor.

Same circuit, same identities and the same results as the torch path in :mod:`vkd_policy.fused`
(tests compare both with each other and with PennyLane's ``lightning.qubit``); the torch path
remains for other devices and dtypes, where no C compiler is found, and with ``VKD_FUSED=torch``.

Built on first use with ``-O3 -march=native`` (:mod:`vkd_env.cbuild`; the cache key includes the
CPU's feature flags, the machine and the compiler). Where it cannot be built or loaded, one warning
says why and :func:`circuit` (and :mod:`vkd_policy.fused`) use the torch path.
"""
from __future__ import annotations

import ctypes
import os
import threading
from pathlib import Path

import torch

from vkd_env import cbuild

SOURCE_BYTES = Path(__file__).with_name("_circuit.c").read_bytes()  # read at import (see vkd_env.raster)
# amplitude_raw: the amplitude circuit on raw features, normalised in the kernel (with the zero
# rule of vkd_policy.heads); for features that need no gradient (a frozen encoder's)
KINDS = {"angle": 0, "amplitude": 1, "amplitude_raw": 2}
SUFFIX = {torch.float32: "_f", torch.float64: "_d"}
MAX_QUBITS = 12  # = MAX_QUBITS in _circuit.c
MAX_THREADS = 16  # = MAX_THREADS in _circuit.c (more are clamped there)
MAX_BATCH = 2 ** 31 - 1 - 32  # the kernels take the batch as a C int (and round it up to tiles of 32)
_LIB: list = []  # [library or None], once per process
_LOAD = threading.Lock()
# Threads per call: the calling thread and worker threads that the kernels keep between calls
# (they spin for 0.3 ms after a task, then sleep). 1 by default: a sweep runs one job per core.
# ``vkd distill --threads N`` uses N in its training steps and torch one thread there: torch's idle
# OpenMP workers spin as well, and kernel threads competing with them made steps slower. Measured,
# training step at batch 256 with torch on one thread, one -> two kernel threads: angle 1.05 ->
# 0.74-0.80 ms, amplitude 1.18-1.43 -> 0.75 ms (a thread created per call instead: no gain).
# 0: torch.get_num_threads().
THREADS = 1


class CircuitArgumentError(ValueError):
    """Inputs or weights that the circuit kernels cannot take (the message: expected vs got)."""


def _configure(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    for suffix in SUFFIX.values():
        fwd = getattr(lib, f"vkd_circuit_forward{suffix}")
        fwd.argtypes, fwd.restype = [I, I, I, P, P, P, P, I], I
        bwd = getattr(lib, f"vkd_circuit_backward{suffix}")
        bwd.argtypes, bwd.restype = [I, I, I, P, P, P, P, P, P, I], I
    lib.vkd_circuit_tile.argtypes, lib.vkd_circuit_tile.restype = [], I
    if lib.vkd_circuit_tile() != 32:
        raise AttributeError("vkd_circuit_tile: the library's tile is not 32")


def library():
    """The loaded kernels, or None (no compiler or a failed build, warned about once; or ``VKD_FUSED=torch``)."""
    if os.environ.get("VKD_FUSED", "c") == "torch":
        return None
    if not _LIB:
        with _LOAD:
            if not _LIB:
                _LIB.append(cbuild.load(SOURCE_BYTES, "vkd_circuit", ("-O3", "-march=native"), _configure))
    return _LIB[0]


def usable(inputs: torch.Tensor, weights: torch.Tensor) -> bool:
    return (inputs.device.type == "cpu" and weights.device.type == "cpu" and inputs.dtype in SUFFIX
            and weights.dtype == inputs.dtype and inputs.dim() == 2 and library() is not None)


def check_arguments(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> int:
    """The qubit count n, after checking what every implementation needs: ``kind``, tensors of one
    floating dtype on one device, weights [2, n, 2] with 1 <= n <= 12, inputs [B, n] (angle) or
    [B, 2^n] (amplitude, amplitude_raw). Raises CircuitArgumentError (a ValueError) or TypeError."""
    if kind not in KINDS:
        raise CircuitArgumentError(f"unknown circuit kind {kind!r}: expected one of {', '.join(KINDS)}")
    if not isinstance(inputs, torch.Tensor) or not isinstance(weights, torch.Tensor):
        raise TypeError(f"circuit inputs and weights: expected torch tensors, got "
                        f"{type(inputs).__name__} and {type(weights).__name__}")
    ws = weights.shape
    if len(ws) != 3 or ws[0] != 2 or ws[2] != 2 or not 1 <= ws[1] <= MAX_QUBITS:
        raise CircuitArgumentError(f"circuit weights: expected shape [2, n, 2] with 1 <= n <= {MAX_QUBITS}, "
                                   f"got {list(ws)}")
    n = ws[1]
    width = n if kind == "angle" else 2 ** n
    if inputs.dim() != 2 or inputs.shape[1] != width:
        want = "n" if kind == "angle" else "2^n"
        raise CircuitArgumentError(f"{kind} circuit inputs: expected shape [B, {want}] = [B, {width}] for weights "
                                   f"{list(ws)}, got {list(inputs.shape)}")
    if inputs.dtype != weights.dtype or not inputs.dtype.is_floating_point:
        raise CircuitArgumentError(f"circuit inputs and weights: expected one floating dtype, got inputs "
                                   f"{inputs.dtype} and weights {weights.dtype} (convert with .to(inputs.dtype))")
    if inputs.device != weights.device:
        raise CircuitArgumentError(f"circuit inputs and weights: expected one device, got inputs on {inputs.device} "
                                   f"and weights on {weights.device}")
    return n


def _check_c(inputs: torch.Tensor, weights: torch.Tensor) -> None:
    """What the C kernels need on top of check_arguments: dense CPU tensors in float32/64, a batch that fits."""
    if inputs.device.type != "cpu" or inputs.dtype not in SUFFIX:
        raise CircuitArgumentError(f"the C circuit kernels take CPU tensors in float32 or float64, got "
                                   f"{inputs.dtype} on {inputs.device} (use vkd_policy.fused, which picks the torch path)")
    if inputs.layout != torch.strided or weights.layout != torch.strided:
        raise CircuitArgumentError(f"the C circuit kernels take dense tensors, got layouts {inputs.layout} and {weights.layout}")
    if inputs.shape[0] > MAX_BATCH:
        raise CircuitArgumentError(f"circuit inputs: expected a batch of at most {MAX_BATCH} samples, got {inputs.shape[0]}")


def _dense(t: torch.Tensor) -> torch.Tensor:
    """``t`` as a C-contiguous array of its own values (no negation bit left for C to miss)."""
    t = t.detach().resolve_neg().contiguous()
    if not t.is_contiguous():  # cannot happen; a last guard before a raw pointer goes to C
        raise CircuitArgumentError(f"a tensor of shape {list(t.shape)} could not be made contiguous")
    return t


# Buffers for the saved states, reused: a fresh 2-3 MB tensor per step cost page faults (the
# allocator hands big blocks back to the OS). A buffer returns here after its backward pass. The
# lock: forward and backward passes on several threads share the pool (ctypes drops the GIL).
_FREE: list[torch.Tensor] = []
_POOL = threading.Lock()


def _after_fork_in_child() -> None:
    """A forked child starts with a fresh lock (another thread may have held it at the fork) and pool."""
    global _POOL, _LOAD
    _POOL, _LOAD = threading.Lock(), threading.Lock()
    _FREE.clear()


os.register_at_fork(after_in_child=_after_fork_in_child)


def _take_buffer(numel: int, dtype: torch.dtype) -> torch.Tensor:
    with _POOL:
        for i, buf in enumerate(_FREE):
            if buf.dtype == dtype and buf.numel() >= numel:
                return _FREE.pop(i)[:numel]
        if len(_FREE) > 4:
            _FREE.clear()
    return torch.empty(numel, dtype=dtype)


def _check(code: int, what: str) -> None:
    if code != 0:
        reason = {-1: "out of memory", -2: "unsupported qubit count", -3: "invalid arguments"}.get(code, "unknown")
        raise RuntimeError(f"the C circuit kernel failed in {what} (code {code}: {reason})")


def _saved_numel(batch: int, n: int) -> int:
    return -(-batch // 32) * 3 * 2 ** n * 32


class CircuitFunction(torch.autograd.Function):
    """<Z_q> [B, n] of the ``kind`` circuit; inputs are angles [B, n], states [B, 2^n] or (amplitude_raw)
    unnormalised features [B, 2^n]. Every argument is checked here before the C call."""

    @staticmethod
    def forward(ctx, kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        n = check_arguments(kind, inputs, weights)
        _check_c(inputs, weights)
        if kind == "amplitude_raw" and ctx.needs_input_grad[1]:
            raise ValueError("amplitude_raw computes no input gradient: normalise the features first (circuit_inputs)")
        lib = library()
        if lib is None:
            raise RuntimeError("the C circuit kernels are not available (see the warning; or VKD_FUSED=torch): "
                               "use vkd_policy.circuit_c.circuit or vkd_policy.fused, which fall back to torch")
        threads = THREADS or torch.get_num_threads()
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
            raise CircuitArgumentError(f"circuit_c.THREADS: expected an int >= 0, got {THREADS!r}")
        inputs, weights = _dense(inputs), _dense(weights)
        batch = inputs.shape[0]
        out = torch.empty(batch, n, dtype=inputs.dtype)
        # the states the backward pass needs, kept instead of recomputed (3 x 2^n values per sample)
        save = None
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            save = _take_buffer(_saved_numel(batch, n), inputs.dtype)
            if save.numel() != _saved_numel(batch, n) or save.dtype != inputs.dtype or not save.is_contiguous():
                raise RuntimeError("the saved-state buffer pool handed out a wrong buffer (a bug)")
        _check(getattr(lib, f"vkd_circuit_forward{SUFFIX[inputs.dtype]}")(
            KINDS[kind], n, batch, inputs.data_ptr(), weights.data_ptr(), out.data_ptr(),
            save.data_ptr() if save is not None and save.numel() else None, min(threads, MAX_THREADS)), "forward")
        ctx.kind, ctx.threads, ctx.released, ctx.readers, ctx.lib = kind, min(threads, MAX_THREADS), False, 0, lib
        ctx.save_for_backward(inputs, weights, save if save is not None else torch.empty(0, dtype=inputs.dtype))
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        inputs, weights, save = ctx.saved_tensors
        batch, n = inputs.shape[0], weights.shape[1]
        if tuple(grad_out.shape) != (batch, n):
            raise CircuitArgumentError(f"circuit output gradient: expected shape [{batch}, {n}], got {list(grad_out.shape)}")
        if grad_out.device.type != "cpu" or not grad_out.dtype.is_floating_point:
            raise CircuitArgumentError(f"circuit output gradient: expected a floating CPU tensor, got "
                                       f"{grad_out.dtype} on {grad_out.device}")
        grad_out = _dense(grad_out.to(inputs.dtype))
        grad_w = torch.empty(weights.shape, dtype=torch.float64)
        grad_in = torch.empty_like(inputs) if ctx.needs_input_grad[1] else None
        # the saved states, if still there: a reader count keeps them out of the pool while any
        # backward pass (threads sharing a retained graph) reads them
        with _POOL:
            use_saved = bool(save.numel()) and not ctx.released and save.numel() >= _saved_numel(batch, n)
            if use_saved:
                ctx.readers += 1
        try:
            _check(getattr(ctx.lib, f"vkd_circuit_backward{SUFFIX[inputs.dtype]}")(
                KINDS[ctx.kind], n, batch, inputs.data_ptr(), weights.data_ptr(), grad_out.data_ptr(),
                grad_w.data_ptr(), grad_in.data_ptr() if grad_in is not None else None,
                save.data_ptr() if use_saved else None, ctx.threads), "backward")
        finally:
            if use_saved:
                with _POOL:
                    ctx.readers -= 1
                    if ctx.readers == 0 and not ctx.released:
                        ctx.released = True  # a later backward (retain_graph) recomputes the states instead
                        _FREE.append(save)
        return None, grad_in, grad_w.to(weights.dtype) if ctx.needs_input_grad[2] else None


def circuit(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the ``kind`` circuit by the C kernels, arguments checked first.

    Raises:
        CircuitArgumentError: inputs or weights that do not fit the circuit.
        RuntimeError: the kernels are not available here; :mod:`vkd_policy.fused` (which falls back to
            torch ops) is the entry point that always works.
    """
    check_arguments(kind, inputs, weights)
    if library() is None:
        raise RuntimeError("the C circuit kernels are not available (see the NativeFallbackWarning): call "
                           "vkd_policy.fused.angle_circuit / amplitude_circuit, which use torch ops instead")
    return CircuitFunction.apply(kind, inputs, weights)
