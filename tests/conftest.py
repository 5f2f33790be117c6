"""Shared test set-up: an isolated ROS 2 domain per test run, the workspace overlay, process helpers."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "ros2_ws" / "install"

# One DDS domain per test run, never the shell's, discovery kept on loopback: a domain in 1..50 that
# this run holds a lock on (vkd's own loops take 51..100 the same way), so parallel runs never meet.
from vkd_train.launch.processes import claim_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(claim_domain(range(1, 51)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("PYTHONUNBUFFERED", "1")
if "AMENT_PREFIX_PATH" not in os.environ and INSTALL.is_dir():
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(
        str(p) for p in sorted(INSTALL.iterdir()) if (p / "share" / "ament_index").is_dir()
    )
VENV_BIN = Path(sys.executable).parent
# A shell starts background jobs (`make test &`) with SIGINT ignored, and children inherit that: the
# Ctrl-C tests would then test nothing. The tests' processes get SIGINT's default (exec resets a
# handled signal to its default; an ignored one stays ignored).
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
os.environ["PATH"] = f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}"


class Processes:
    """Starts real processes for a test and makes sure none outlives it."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []

    def start(self, cmd: list[str], **kwargs) -> subprocess.Popen:
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.STDOUT)
        kwargs.setdefault("text", True)
        proc = subprocess.Popen(cmd, start_new_session=True, **kwargs)
        self.started.append(proc)
        return proc

    def python(self, code: str, *args: str, **kwargs) -> subprocess.Popen:
        return self.start([sys.executable, "-c", code, *args], **kwargs)

    def stop_all(self) -> None:
        for proc in self.started:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=10)


@pytest.fixture
def procs():
    p = Processes()
    yield p
    p.stop_all()


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
