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

# One BLAS/OpenMP thread per process, set before anything imports torch and inherited by every node and
# command a test starts: `make test` runs one xdist worker per core, and a worker's torch on 2 threads
# besides a node or a second worker oversubscribes the cores; tiny ops then spin-wait (measured under
# load: a 1-round DAgger bootstrap 38.8 s on torch's default 2 threads, 7.6 s on 1). A command that sets
# its own threads (`--threads`, head_node's `threads`) still does.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# One DDS domain per test run, never the shell's, discovery kept on loopback: a domain in 1..50 that
# this run holds a lock on (vkd's own loops take 51..100 the same way), so parallel runs never meet.
from vkd_train.launch.processes import claim_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(claim_domain(range(1, 51)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# the Fast DDS profile vkd's nodes use (vkd_env.dds), for this process's own test clients too; the
# shell's choice of profile, if any, is kept as a user's would be
from vkd_env.dds import use_vkd_profile  # noqa: E402

use_vkd_profile()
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
    """Starts real processes for a test and makes sure none outlives it.

    A process's output goes to a log file, never to a pipe nobody reads (a full pipe blocks the node
    writing to it); :meth:`output` waits for the process and returns its log.
    """

    def __init__(self, log_dir: Path) -> None:
        self.started: list[subprocess.Popen] = []
        self.log_dir = log_dir

    def start(self, cmd: list[str], **kwargs) -> subprocess.Popen:
        log = None
        if "stdout" not in kwargs:
            log = self.log_dir / f"proc{len(self.started)}-{Path(cmd[0]).name}.log"
            kwargs["stdout"] = open(log, "w")
            kwargs.setdefault("stderr", subprocess.STDOUT)
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        kwargs.setdefault("text", True)
        try:
            proc = subprocess.Popen(cmd, start_new_session=True, **kwargs)
        finally:
            if log is not None:
                kwargs["stdout"].close()  # the child has its own descriptor
        proc.log_path = log
        self.started.append(proc)
        return proc

    def python(self, code: str, *args: str, **kwargs) -> subprocess.Popen:
        return self.start([sys.executable, "-c", code, *args], **kwargs)

    @staticmethod
    def log(proc: subprocess.Popen) -> str:
        """What ``proc`` has written so far."""
        return proc.log_path.read_text(errors="replace") if proc.log_path else ""

    def output(self, proc: subprocess.Popen, timeout: float) -> str:
        """Wait for ``proc`` to end (``subprocess.TimeoutExpired`` after ``timeout``); its whole log."""
        proc.wait(timeout=timeout)
        return self.log(proc)

    def stop_all(self) -> None:
        for proc in self.started:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=10)


@pytest.fixture
def procs(tmp_path_factory):
    p = Processes(tmp_path_factory.mktemp("logs"))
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


#: Fixtures that start ROS 2 processes: a test using one must say so with the ``ros`` marker.
ROS_FIXTURES = {"procs", "recorded", "bag", "client", "observer"}


def pytest_collection_modifyitems(config, items):
    unmarked = [item.nodeid for item in items
                if ROS_FIXTURES & set(getattr(item, "fixturenames", ())) and item.get_closest_marker("ros") is None]
    if unmarked:
        raise pytest.UsageError("tests that start ROS 2 processes without @pytest.mark.ros: " + ", ".join(unmarked))
    # longest files first (measured wall time, 2 workers, 2026-12-18): `make test` runs two pytest-xdist
    # workers that take whole files in this order, so the long ones start early and both end together
    first = {name: rank for rank, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: first.get(Path(str(item.fspath)).name, len(first)))  # stable: the rest keep their order


#: The test files that take longest, longest first (see pytest_collection_modifyitems).
LONGEST_FILES = ("test_distill.py", "test_node_trust.py", "test_teacher.py", "test_ros2_verbs.py", "test_bags.py",
                 "test_sweep_report.py", "test_finetune.py", "test_toy_task.py", "test_robustness.py", "test_namespaces.py",
                 "test_device.py", "test_head_frames.py",
                 "test_lifecycle.py", "test_params_file.py", "test_loop.py", "test_routes.py", "test_faults.py")
