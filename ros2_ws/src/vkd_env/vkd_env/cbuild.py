"""Builds a C source into a shared library with the system compiler, once, cached by content, and loads it.

Used for vkd's small C kernels (the renderer's rasteriser, the heads' circuit simulation). The
library goes to ``$VKD_CACHE`` (default ``~/.cache/vkd``) under a name keyed by the source, the
compiler flags, the machine (``platform.machine()``), the compiler's identity (``$CC`` or ``cc``,
and the first line of its ``--version``) and, for ``-march=native`` builds, the CPU's feature flags:
a cache shared between machines or compilers never hands one a library built for another.

:func:`load` never raises for a build or cache problem. In every failure the caller gets None and
uses its pure numpy/torch path, with one :class:`NativeFallbackWarning` per library and process
saying why (no compiler, the compiler's error output, a library that does not load):

* the cache directory is used only if it is owned by this user and not writable by group or
  others, and a cached library only if it is a regular file with the same owner and modes (a library
  at a predictable name in a shared directory would run anyone's code); where the directory cannot
  be made, written or trusted (a read-only ``$HOME``, usual on robots), the library is built in a
  private temporary directory instead, loaded, and the file removed (the warning says so);
* a cached library that does not load (corrupt, truncated) or lacks a symbol is rebuilt once;
* libraries are written atomically (a temporary file in the same directory, then ``os.replace``):
  concurrent first uses never see a half-written file.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import stat
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Callable

# the compiler's output kept in a warning: its first lines name the error
STDERR_CHARS = 1500


class NativeFallbackWarning(RuntimeWarning):
    """A C kernel could not be built or loaded from the cache; the message says why and what was done."""


class BuildError(Exception):
    """Why a library could not be built or loaded (the text goes into the warning)."""


_WARNED: set[str] = set()  # libraries (stems) warned about in this process
_LOCK = threading.Lock()
_IDENTITY: dict[tuple[str, ...], str] = {}


def cache_dir() -> Path:
    """``$VKD_CACHE``, else ``~/.cache/vkd`` (raises BuildError where there is no home directory)."""
    override = os.environ.get("VKD_CACHE")
    if override:
        return Path(override).expanduser().absolute()
    try:
        return Path.home() / ".cache" / "vkd"
    except (RuntimeError, KeyError) as error:  # no HOME and no password entry
        raise BuildError(f"no home directory for the cache ({error}); set VKD_CACHE") from None


def warn_once(stem: str, message: str) -> None:
    """One NativeFallbackWarning per library and process."""
    with _LOCK:
        if stem in _WARNED:
            return
        _WARNED.add(stem)
    warnings.warn(f"vkd C kernels {stem!r}: {message}", NativeFallbackWarning, stacklevel=3)


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def compiler() -> list[str]:
    """The compiler's command (``$CC``, split like a shell would, else ``cc`` or ``gcc`` on PATH)."""
    cc = os.environ.get("CC")
    if cc:
        argv = shlex.split(cc)
        if argv:
            return argv
    found = shutil.which("cc") or shutil.which("gcc")
    if found is None:
        raise BuildError("no C compiler found (install gcc, or set CC)")
    return [found]


def compiler_identity(cc: list[str]) -> str:
    """The first line of ``cc --version``, once per process and compiler."""
    key = tuple(cc)
    if key not in _IDENTITY:
        try:
            done = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError) as error:
            raise BuildError(f"the C compiler {shlex.join(cc)!r} does not run ({error})") from None
        lines = done.stdout.strip().splitlines()
        if done.returncode != 0 or not lines:
            raise BuildError(f"the C compiler {shlex.join(cc)!r} does not run (`--version` exited "
                             f"{done.returncode}: {_tail(done.stderr)})")
        _IDENTITY[key] = lines[0].strip()
    return _IDENTITY[key]


def cache_key(source: bytes, flags: tuple[str, ...], cc: list[str], identity: str) -> str:
    parts = [hashlib.sha256(source).hexdigest(), " ".join(flags), platform.machine(), shlex.join(cc), identity]
    if "-march=native" in flags:
        parts.append(_cpu_flags())
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def cache_path(source: bytes, stem: str, flags: tuple[str, ...] = ("-O3",)) -> Path:
    """Where :func:`load` keeps this library (raises BuildError where no compiler or cache directory works)."""
    cc = compiler()
    return cache_dir() / f"{stem}_{cache_key(source, flags, cc, compiler_identity(cc))}.so"


def _tail(text: str) -> str:
    text = (text or "").strip()
    return text if len(text) <= STDERR_CHARS else text[:STDERR_CHARS] + " [...]"


def unsafe(path: Path, directory: bool) -> str | None:
    """Why ``path`` may not be trusted (not ours, writable by group or others, not a plain file), or None."""
    try:
        st = os.stat(path) if directory else os.lstat(path)
    except OSError as error:
        return f"{path} cannot be read ({error.strerror})"
    if directory and not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a directory"
    if not directory and not stat.S_ISREG(st.st_mode):
        return f"{path} is not a regular file"
    if st.st_uid != os.getuid():
        return f"{path} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{path} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _compile(cc: list[str], source: bytes, flags: tuple[str, ...], target: Path) -> None:
    """Compiles into ``target`` atomically; OSError: the directory cannot be written; BuildError: the compiler failed."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}-", suffix=".so", dir=target.parent)
    os.close(fd)
    src = None
    try:
        fd, src = tempfile.mkstemp(prefix=f".{target.stem}-", suffix=".c", dir=target.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(source)
        try:
            done = subprocess.run([*cc, *flags, "-shared", "-fPIC", "-o", tmp, src, "-lm"],
                                  capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as error:
            raise BuildError(f"the C compiler {shlex.join(cc)!r} failed to run ({error})") from None
        if done.returncode != 0:
            raise BuildError(f"compiling failed ({shlex.join(cc)} exited {done.returncode}): "
                             f"{_tail(done.stderr or done.stdout)}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)  # atomic: concurrent first uses never see a half-written file
    finally:
        Path(tmp).unlink(missing_ok=True)
        if src is not None:
            Path(src).unlink(missing_ok=True)


def _open(path: Path, configure: Callable[[ctypes.CDLL], None] | None) -> ctypes.CDLL:
    """The library at ``path`` (checked to be ours first), configured. OSError/AttributeError: it does not load."""
    for where, directory in ((path.parent, True), (path, False)):
        why = unsafe(where, directory)
        if why is not None:
            raise PermissionError(why)
    lib = ctypes.CDLL(str(path))
    if configure is not None:
        configure(lib)  # argtypes, restypes: AttributeError on a missing symbol
    return lib


def _prepare_dir(directory: Path) -> None:
    """Makes the cache directory (0700) and checks that it is ours; BuildError says why it is not usable."""
    try:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as error:
        raise BuildError(f"the cache directory {directory} cannot be created ({error.strerror})") from None
    why = unsafe(directory, True)
    if why is not None:
        raise BuildError(f"the cache directory is not safe to load from: {why}")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise BuildError(f"the cache directory {directory} is not writable")


def load(source: bytes, stem: str, flags: tuple[str, ...] = ("-O3",),
         configure: Callable[[ctypes.CDLL], None] | None = None) -> ctypes.CDLL | None:
    """``source`` compiled with ``flags`` (cached as ``<cache>/<stem>_<key>.so``), loaded and passed
    to ``configure``; None (after one warning saying why) where that fails."""
    notes: list[str] = []
    try:
        cc = compiler()
        key = cache_key(source, flags, cc, compiler_identity(cc))
        name = f"{stem}_{key}.so"
        try:
            directory = cache_dir()
            _prepare_dir(directory)
        except BuildError as error:
            notes.append(str(error))
            directory = None
        if directory is not None:
            target = directory / name
            if os.path.lexists(target):
                try:
                    return _open(target, configure)
                except OSError as error:  # corrupt, truncated, not ours: replaced below
                    notes.append(f"the cached library {target} was not loaded ({error}); rebuilt it")
                except AttributeError as error:  # loaded, so the same path would give it again
                    notes.append(f"the cached library {target} lacks a symbol ({error})")
                    directory = None
        if directory is not None:
            try:
                _compile(cc, source, flags, target)
            except OSError as error:  # the directory cannot be written after all: build privately
                notes.append(f"{target} could not be written ({error})")
            else:
                try:
                    lib = _open(target, configure)
                except (OSError, AttributeError) as error:
                    raise BuildError(f"the library just built, {target}, does not load ({error})") from None
                if notes:
                    warn_once(stem, "; ".join(notes))
                return lib
        # a private directory (0700, ours), removed right after loading: the mapping outlives the file
        try:
            with tempfile.TemporaryDirectory(prefix=f"{stem}-") as private:
                target = Path(private) / name
                _compile(cc, source, flags, target)
                lib = _open(target, configure)
        except (OSError, AttributeError) as error:
            raise BuildError(f"building in a private temporary directory failed too ({error})") from None
        warn_once(stem, "; ".join(notes) + "; built it in a private temporary directory instead "
                        "(set VKD_CACHE to a directory of your own to keep it)")
        return lib
    except BuildError as error:
        warn_once(stem, "; ".join([*notes, str(error)]) + "; using the pure numpy/torch path instead (slower)")
        return None
