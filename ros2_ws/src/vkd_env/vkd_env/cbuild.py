"""Builds a C source into a shared library with the system compiler, once, cached by content.

Used for vkd's small C kernels (the renderer's rasteriser, the heads' circuit simulation). The
library goes to ``$VKD_CACHE`` (default ``~/.cache/vkd``) under a name keyed by the source, the
compiler flags and, for ``-march=native`` builds, the CPU's feature flags (a cache shared between
machines never hands one a library it cannot run). Returns None where no compiler works: callers
then use their pure-Python path.
"""
from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path


def cache_dir() -> Path:
    return Path(os.environ.get("VKD_CACHE", Path.home() / ".cache" / "vkd"))


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build(source: bytes, stem: str, flags: tuple[str, ...] = ("-O3",)) -> Path | None:
    """The path of ``source`` compiled with ``flags`` into ``<cache>/<stem>_<key>.so``, or None."""
    key = hashlib.sha256(source + " ".join(flags).encode()
                         + (_cpu_flags().encode() if "-march=native" in flags else b"")).hexdigest()[:16]
    target = cache_dir() / f"{stem}_{key}.so"
    if target.is_file():
        return target
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    src = Path(tmp).with_suffix(".c")
    try:
        src.write_bytes(source)
        subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", tmp, str(src), "-lm"],
                       check=True, capture_output=True, timeout=120)
        os.replace(tmp, target)  # atomic: concurrent first uses never see a half-written file
    except (OSError, subprocess.SubprocessError):
        Path(tmp).unlink(missing_ok=True)
        return None
    finally:
        src.unlink(missing_ok=True)
    return target
