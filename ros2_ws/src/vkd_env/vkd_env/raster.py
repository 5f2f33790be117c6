"""Loads the C kernels of the fast renderer (``_raster.c``), compiling them on first use.

The library is built with the system C compiler (:mod:`vkd_env.cbuild`, cached in ``$VKD_CACHE``,
default ``~/.cache/vkd``, keyed by the source's hash) and loaded with ctypes. Where no compiler
is available the renderer falls back to its numpy kernels: same pixels, slower.
"""
from __future__ import annotations

import ctypes
import os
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
_I = ctypes.c_int
_D = ctypes.c_double


def load():
    """The ctypes library with typed functions, or None (then use the numpy kernels)."""
    if os.environ.get("VKD_RASTER") == "numpy":
        return None
    path = cbuild.build(SOURCE_BYTES, "vkd_raster")
    if path is None:
        return None
    lib = ctypes.CDLL(str(path))
    _V = ctypes.c_void_p
    _U8 = np.ctypeslib.ndpointer(dtype=np.uint8, flags="C_CONTIGUOUS")
    lib.vkd_canvas_new.argtypes = [_I, _I, _DP, _IP, _DP, _IP, _DP, _DP, _D]
    lib.vkd_canvas_new.restype = _V
    lib.vkd_canvas_free.argtypes = [_V]
    lib.vkd_canvas_free.restype = None
    lib.vkd_cartpole.argtypes = [_V, _DP, _I, _I, _DP, _I, _D, _D, _D, _U8]
    lib.vkd_cartpole.restype = None
    lib.vkd_acrobot.argtypes = [_V, _DP, _I, _I, _DP, _I, _D, _D, _U8]
    lib.vkd_acrobot.restype = None
    return lib
