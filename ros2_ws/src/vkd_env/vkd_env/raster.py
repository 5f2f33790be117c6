"""Loads the C kernels of the fast renderer (``_raster.c``), compiling them on first use.

The library is built with the system C compiler (:mod:`vkd_env.cbuild`, cached in ``$VKD_CACHE``,
default ``~/.cache/vkd``, keyed by the source's hash, the compiler and the machine) and loaded with
ctypes. Where it cannot be built or loaded the renderer falls back to its numpy kernels (same
pixels, slower) after one warning saying why; ``VKD_RASTER=numpy`` picks them without a warning.

The C functions trust their arguments (sizes, strides, table ranges). :class:`Raster` is the only
way in: it checks every argument here, in Python, and raises ``ValueError`` / ``TypeError`` naming
what was expected and what it got, so that a mistake is an exception, never memory corruption.
"""
from __future__ import annotations

import ctypes
import math
import os
import threading
from pathlib import Path

import numpy as np

from vkd_env import cbuild

SOURCE = Path(__file__).with_name("_raster.c")
# Read once, at import: a process always builds and loads the C source that matches the Python
# bindings it started with, even if the file is edited while it runs (seen: a long job loading a
# newer library with other symbols).
SOURCE_BYTES = SOURCE.read_bytes()
_DP = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
_IP = np.ctypeslib.ndpointer(dtype=np.int32, flags="C_CONTIGUOUS")
_U8 = np.ctypeslib.ndpointer(dtype=np.uint8, flags="C_CONTIGUOUS")
_I = ctypes.c_int
_D = ctypes.c_double
_V = ctypes.c_void_p

FRAME = 84          # the C side writes 84 x 84 frames (its accumulator is 85 x 85)
MAX_SIDE = 10000    # canvas width / height
MAX_RADIUS = 1000   # sprite radius
# |cart position| (CartPole, in metres): the kernel converts pixel coordinates to int; beyond this a
# product could overflow. The renderer clamps far off-screen positions to well inside it (same frame).
MAX_CART_X = 1e4
CART_TRACK_ROW = 100  # CartPole's track row (pygame coordinates): the canvas must have it
INT_MAX = 2 ** 31 - 1

_LIB: list = []  # [Raster or None], once per process
_LOAD = threading.Lock()


def _configure(lib: ctypes.CDLL) -> None:
    lib.vkd_canvas_new.argtypes = [_I, _I, _DP, _IP, _DP, _IP, _DP, _DP, _D]
    lib.vkd_canvas_new.restype = _V
    lib.vkd_canvas_free.argtypes = [_V]
    lib.vkd_canvas_free.restype = None
    lib.vkd_cartpole.argtypes = [_V, _DP, _I, _I, _DP, _I, _D, _D, _D, _U8]
    lib.vkd_cartpole.restype = None
    lib.vkd_acrobot.argtypes = [_V, _DP, _I, _I, _DP, _I, _D, _D, _U8]
    lib.vkd_acrobot.restype = None


def load() -> "Raster | None":
    """The checked kernels, or None (then use the numpy kernels)."""
    if os.environ.get("VKD_RASTER") == "numpy":
        return None
    with _LOAD:
        if not _LIB:
            lib = cbuild.load(SOURCE_BYTES, "vkd_raster", ("-O3",), _configure)
            _LIB.append(Raster(lib) if lib is not None else None)
    return _LIB[0]


# ----------------------------------------------------------------------------- argument checks
def _array(name: str, a, dtype, shape: tuple | None = None, ndim: int | None = None,
           writable: bool = False) -> np.ndarray:
    """``a`` itself if it is a C-contiguous ndarray of ``dtype`` (and ``shape``); else ValueError/TypeError."""
    if not isinstance(a, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array of {np.dtype(dtype).name}, got {type(a).__name__}")
    if a.dtype != dtype:
        raise TypeError(f"{name}: expected dtype {np.dtype(dtype).name}, got {a.dtype}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {a.shape}")
    if not a.flags.c_contiguous:
        raise ValueError(f"{name}: expected a C-contiguous array, got strides {a.strides} for shape {a.shape}")
    if writable and not a.flags.writeable:
        raise ValueError(f"{name}: expected a writable array")
    return a


def _int(name: str, v, low: int, high: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
    if not low <= int(v) <= high:
        raise ValueError(f"{name}: expected {low} <= {name} <= {high}, got {int(v)}")
    return int(v)


def _float(name: str, v, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name}: expected a finite{' positive' if positive else ''} number, got {v}")
    return v


def _in_range(name: str, a: np.ndarray, low: float, high: float) -> None:
    if a.size and not (np.all(a >= low) and np.all(a <= high)):  # NaN fails both
        raise ValueError(f"{name}: expected values in [{low}, {high}], got [{a.min()}, {a.max()}]")


class Canvas:
    """A C canvas and the arrays it points into (private copies, kept alive with it)."""

    def __init__(self, raster: "Raster", w: int, h: int, arrays: tuple[np.ndarray, ...], norm: float):
        self.raster, self.w, self.h, self.arrays, self.norm = raster, w, h, arrays, norm
        self.ptr = raster.lib.vkd_canvas_new(w, h, *arrays, norm)
        if not self.ptr:
            raise MemoryError(f"the C canvas ({w} x {h}) could not be allocated")
        self.lock = threading.Lock()  # a canvas holds one frame's state: one call at a time

    def close(self) -> None:
        ptr, self.ptr = getattr(self, "ptr", None), None
        if ptr:
            self.raster.lib.vkd_canvas_free(ptr)

    __del__ = close


class Raster:
    """The rasteriser's C functions behind argument checks."""

    def __init__(self, lib: ctypes.CDLL):
        self.lib = lib

    def canvas(self, w: int, h: int, background, cols, col_weights, rows, row_weights, frame_background,
               norm: float) -> Canvas:
        """A canvas of ``w`` x ``h`` (background [h, w] in pygame coordinates) with the INTER_AREA tables
        to 84 x 84: per column its first output column (int32 [w], 0..83) and weight (float64 [w], 0..1),
        the same per row (image rows, after the flip), and the background's frame (float64 [84, 84])."""
        w, h = _int("w", w, 1, MAX_SIDE), _int("h", h, 1, MAX_SIDE)
        arrays = (
            _array("background", background, np.float64, (h, w)),
            _array("cols", cols, np.int32, (w,)),
            _array("col_weights", col_weights, np.float64, (w,)),
            _array("rows", rows, np.int32, (h,)),
            _array("row_weights", row_weights, np.float64, (h,)),
            _array("frame_background", frame_background, np.float64, (FRAME, FRAME)),
        )
        for name, a in zip(("cols", "rows"), (arrays[1], arrays[3])):
            _in_range(name, a, 0, FRAME - 1)
        for name, a in zip(("col_weights", "row_weights"), (arrays[2], arrays[4])):
            _in_range(name, a, 0.0, 1.0)
        for name, a in zip(("background", "frame_background"), (arrays[0], arrays[5])):
            if not np.isfinite(a).all():
                raise ValueError(f"{name}: expected finite values")
        copies = tuple(a.copy() for a in arrays)  # the C canvas keeps pointers: nobody else may change them
        for a in copies:
            a.flags.writeable = False
        return Canvas(self, w, h, copies, _float("norm", norm, positive=True))

    def _scene_args(self, canvas: Canvas, states, width: int, sprite, radius: int, values, out):
        if not isinstance(canvas, Canvas) or canvas.raster is not self:
            raise TypeError(f"canvas: expected a Canvas made by this Raster, got {type(canvas).__name__}")
        if not canvas.ptr:
            raise ValueError("canvas: it was closed")
        states = _array("states", states, np.float64, ndim=2)
        n = states.shape[0]
        if states.shape[1] < width:
            raise ValueError(f"states: expected at least {width} values per state, got shape {states.shape}")
        if n > INT_MAX // max(states.shape[1], FRAME * FRAME):
            raise ValueError(f"states: too many states for one call ({n})")
        if not np.isfinite(states[:, :width]).all():
            raise ValueError("states: expected finite values, got NaN or infinity")
        radius = _int("radius", radius, 0, MAX_RADIUS)
        _array("sprite", sprite, np.float64, (2 * radius + 3, 2 * radius + 3))
        _in_range("sprite", sprite, 0.0, 1.0)
        values = [_float(name, v) for name, v in values]
        _array("out", out, np.uint8, (n, FRAME, FRAME), writable=True)
        return states, n, radius, values

    def cartpole(self, canvas: Canvas, states, sprite, radius: int, cart: float, pole: float, axle: float, out) -> None:
        """CartPole frames of ``states`` [n, >=4] (x, x_dot, theta, theta_dot) into ``out`` uint8 [n, 84, 84]."""
        states, n, radius, values = self._scene_args(canvas, states, 4, sprite, radius,
                                                     (("cart", cart), ("pole", pole), ("axle", axle)), out)
        if canvas.h <= CART_TRACK_ROW:
            raise ValueError(f"canvas: CartPole draws its track at row {CART_TRACK_ROW}, the canvas has {canvas.h} rows")
        if n and np.abs(states[:, 0]).max() > MAX_CART_X:
            raise ValueError(f"states: expected cart positions within +-{MAX_CART_X:g}, got {np.abs(states[:, 0]).max():g}")
        with canvas.lock:
            self.lib.vkd_cartpole(canvas.ptr, states, n, states.shape[1], sprite, radius, *values, out)

    def acrobot(self, canvas: Canvas, states, sprite, radius: int, link: float, joint: float, out) -> None:
        """Acrobot frames of ``states`` [n, >=2] (theta1, theta2, ...) into ``out`` uint8 [n, 84, 84]."""
        states, n, radius, values = self._scene_args(canvas, states, 2, sprite, radius,
                                                     (("link", link), ("joint", joint)), out)
        with canvas.lock:
            self.lib.vkd_acrobot(canvas.ptr, states, n, states.shape[1], sprite, radius, *values, out)
