"""The C kernels' boundaries: every argument checked in Python before the call (a mistake is a clear
ValueError/TypeError, never a crash or a read past a tensor), the build cache's failures (each falls
back with one warning saying why, and the results equal the pure path), fork safety and threads.

Calls that could crash the interpreter if a check were missing run in a subprocess: a crash then
fails the test (a signal in the return code) instead of killing pytest."""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import textwrap
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from vkd_env import cbuild, raster
from vkd_env.render import FastRenderer
from vkd_policy import circuit_c, fused


def _python(code: str, timeout: float = 180, env: dict | None = None, wrap: list[str] | None = None):
    """Runs ``code`` in a fresh interpreter; returns the CompletedProcess (a crash: returncode < 0)."""
    full = {**os.environ, **(env or {})}
    return subprocess.run([*(wrap or []), sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=timeout, env=full)


def _survived(proc) -> str:
    assert proc.returncode >= 0, f"killed by signal {-proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, f"exit {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


# ----------------------------------------------------------------------------- circuit: bad arguments
#: The end of a bad-argument script run in a subprocess: every ``cases`` entry (call, message pattern)
#: is called after ``reset()``, and what it did is printed as JSON ("ok": the expected clear error).
REPORT_CASES = r'''
import json, re
report = {}
for name, (call, pattern) in cases.items():
    reset()
    try:
        got = call()
        report[name] = f"no error (returned {type(got).__name__})"
    except (ValueError, TypeError) as error:
        report[name] = "ok" if re.search(pattern, str(error)) else f"wrong message: {error}"
    except Exception as error:
        report[name] = f"wrong exception {type(error).__name__}: {error}"
print(json.dumps(report))
'''

BAD_CIRCUIT_CALLS = r'''
import json, math, torch
from vkd_policy import circuit_c, fused

def grad(run, x, w):
    out = run(x, w)
    out.sum().backward()
    return out

w8 = torch.rand(2, 8, 2)
w9 = torch.rand(2, 9, 2)
cases = {
    # the review's findings: 4-wide inputs for 8 qubits, [4096, 1] inputs in a backward pass, [2, 8] weights
    "angle 4 wide for 8 qubits": (lambda: fused.angle_circuit(torch.rand(64, 4), w8), r"\[B, 8\].*got \[64, 4\]"),
    "angle [4096, 1] backward": (lambda: grad(fused.angle_circuit, torch.rand(4096, 1, requires_grad=True),
                                              w8.clone().requires_grad_()), r"got \[4096, 1\]"),
    "weights [2, 8]": (lambda: fused.angle_circuit(torch.rand(5, 8), torch.rand(2, 8)), r"\[2, n, 2\].*got \[2, 8\]"),
    "weights [2, 8, 1]": (lambda: circuit_c.circuit("angle", torch.rand(5, 8), torch.rand(2, 8, 1)), r"got \[2, 8, 1\]"),
    "weights [3, 8, 2]": (lambda: circuit_c.circuit("angle", torch.rand(5, 8), torch.rand(3, 8, 2)), r"got \[3, 8, 2\]"),
    "weights 13 qubits": (lambda: circuit_c.circuit("angle", torch.rand(5, 13), torch.rand(2, 13, 2)), r"n <= 12"),
    "weights 0 qubits": (lambda: circuit_c.circuit("angle", torch.rand(5, 0), torch.rand(2, 0, 2)), r"1 <= n"),
    "angle 3-d inputs": (lambda: circuit_c.circuit("angle", torch.rand(2, 5, 8), w8), r"got \[2, 5, 8\]"),
    "angle 1-d inputs": (lambda: circuit_c.circuit("angle", torch.rand(8), w8), r"got \[8\]"),
    "amplitude 256 wide for 9 qubits": (lambda: fused.amplitude_circuit(torch.rand(40, 256), w9), r"\[B, 512\].*got \[40, 256\]"),
    "amplitude backward 511 wide": (lambda: grad(fused.amplitude_circuit, torch.rand(33, 511, requires_grad=True),
                                                 w9.clone().requires_grad_()), r"got \[33, 511\]"),
    "amplitude_raw 1024 wide": (lambda: grad(lambda x, w: circuit_c.circuit("amplitude_raw", x, w), torch.rand(40, 1024),
                                             w9.clone().requires_grad_()), r"\[B, 512\].*got \[40, 1024\]"),
    "amplitude_raw input gradient": (lambda: circuit_c.circuit("amplitude_raw", torch.rand(4, 512, requires_grad=True), w9),
                                     r"no input gradient"),
    "float32 inputs, float64 weights": (lambda: fused.angle_circuit(torch.rand(5, 8), w8.double()), r"float32.*float64"),
    "float64 inputs, float32 weights (C)": (lambda: circuit_c.circuit("amplitude", torch.rand(5, 512).double(), w9),
                                            r"float64.*float32"),
    "int inputs": (lambda: circuit_c.circuit("angle", torch.ones(5, 8, dtype=torch.int64), w8.long()), r"floating dtype"),
    "float16 into the C kernels": (lambda: circuit_c.CircuitFunction.apply("angle", torch.rand(5, 8).half(), w8.half()),
                                   r"float32 or float64"),
    "batch past a C int": (lambda: circuit_c.circuit("angle", torch.zeros(1, 8).expand(2 ** 31, 8), w8), r"at most"),
    "unknown kind": (lambda: circuit_c.circuit("angel", torch.rand(5, 8), w8), r"unknown circuit kind"),
    "not a tensor": (lambda: circuit_c.circuit("angle", [[0.0] * 8], w8), r"expected torch tensors"),
    "inputs on another device": (lambda: circuit_c.circuit("angle", torch.rand(5, 8, device="meta"), w8), r"one device"),
    "sparse inputs": (lambda: circuit_c.CircuitFunction.apply("angle", torch.rand(5, 8).to_sparse(), w8),
                      r"dense|layout|strides"),
    "negative THREADS": (lambda: (setattr(circuit_c, "THREADS", -2), circuit_c.circuit("angle", torch.rand(5, 8), w8)),
                         r"THREADS"),
}
def reset():
    circuit_c.THREADS = 1
''' + REPORT_CASES


def test_bad_circuit_arguments_raise_clear_errors_never_crash():
    out = _survived(_python(BAD_CIRCUIT_CALLS)).strip().splitlines()[-1]
    report = json.loads(out)
    bad = {k: v for k, v in report.items() if v != "ok"}
    assert not bad, bad


# ----------------------------------------------------------------------------- circuit: unusual valid inputs
def _both(kind: str, x: torch.Tensor, w: torch.Tensor, x_grad: bool, w_grad: bool):
    """(out, x.grad, w.grad) of the C kernels and of the torch simulation for the same leaves."""
    results = []
    for impl in ("c", "torch"):
        xs = x.detach()  # the same layout for both (the layout is the point)
        xs = xs.requires_grad_() if x_grad else xs
        ws = w.detach().requires_grad_(w_grad) if w_grad else w.detach()
        if impl == "c":
            out = circuit_c.circuit(kind, xs, ws)
        elif kind == "angle":
            out = fused.angle_circuit_torch(xs, ws)
        else:
            out = fused.amplitude_circuit_torch(xs, ws)
        coeffs = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape)
        if x_grad or w_grad:
            (out * coeffs).sum().backward()
        results.append((out.detach(), xs.grad if x_grad else None, ws.grad if w_grad else None))
        if x_grad:
            xs.grad = None
        if w_grad:
            ws.grad = None
    return results


def _assert_same(results, dtype, batch: int = 1):
    tol = 1e-10 if dtype == torch.float64 else 5e-5
    for k, (got, want) in enumerate(zip(*results)):  # k: 0 output, 1 input gradient, 2 weight gradient
        if want is None:
            assert got is None
            continue
        assert got.shape == want.shape and got.dtype == want.dtype
        # the weight gradient (the last result) sums over the batch: float32 rounding grows with its
        # square root (a 4099 batch differed by 8e-5 of the largest entry, in two orders of summation)
        grows = k == 2 and dtype == torch.float32
        scale = max(1.0, (batch / 64) ** 0.5) if grows else 1.0
        torch.testing.assert_close(got, want, atol=tol * scale * max(1.0, want.abs().max().item() if want.numel() else 1.0),
                                   rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["angle", "amplitude"])
@pytest.mark.parametrize("batch", [0, 1, 31, 33, 4099])
def test_c_kernels_equal_torch_for_every_batch_size(kind, dtype, batch):
    torch.manual_seed(batch)
    n = 6 if kind == "angle" else 5
    x = torch.rand(batch, n if kind == "angle" else 2 ** n, dtype=dtype) * 3
    if kind == "amplitude":
        x = torch.nn.functional.normalize(x + 0.1, dim=1)
    w = torch.rand(2, n, 2, dtype=dtype) * 6
    _assert_same(_both(kind, x, w, True, True), dtype, batch)


def _layouts(kind: str, dtype):
    """Inputs and weights in layouts the C kernels must not misread: transposed, strided, expanded,
    offset into their storage, with a negation bit."""
    n = 7
    width = n if kind == "angle" else 2 ** n
    torch.manual_seed(11)

    def norm(x):
        return torch.nn.functional.normalize(x, dim=1) if kind == "amplitude" else x
    base = norm(torch.rand(45, width, dtype=dtype) + 0.1)
    w = torch.rand(2, n, 2, dtype=dtype) * 6
    yield "contiguous", base, w
    yield "transposed", base.t().contiguous().t(), w
    yield "every other row", norm(torch.rand(90, width, dtype=dtype) + 0.1)[::2], w
    yield "expanded row", base[:1].expand(37, width), w
    yield "offset view", torch.cat([torch.rand(3, width, dtype=dtype), base])[3:], w
    yield "negation bit", torch._neg_view(-base), w
    yield "transposed weights", base, w.permute(2, 1, 0).contiguous().permute(2, 1, 0)
    yield "weights with a negation bit", base, torch._neg_view(-w)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_c_kernels_read_non_contiguous_inputs_and_weights_correctly(kind, dtype):
    for name, x, w in _layouts(kind, dtype):
        try:
            _assert_same(_both(kind, x, w, x_grad=False, w_grad=True), dtype)
            _assert_same(_both(kind, x, w, x_grad=False, w_grad=False), dtype)
        except AssertionError as error:
            raise AssertionError(f"{kind} {dtype} {name}: {error}") from None


@pytest.mark.parametrize("grads", [(True, True), (True, False), (False, True), (False, False)])
@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_c_kernels_for_every_requires_grad_combination(kind, grads):
    torch.manual_seed(12)
    n = 8 if kind == "angle" else 6
    x = torch.rand(40, n) * 3 if kind == "angle" else torch.nn.functional.normalize(torch.rand(40, 2 ** n) + 0.1, dim=1)
    w = torch.rand(2, n, 2) * 6
    _assert_same(_both(kind, x, w, *grads), torch.float32)


def test_amplitude_raw_equals_normalised_amplitude_for_any_layout():
    torch.manual_seed(13)
    feats = torch.relu(torch.randn(512, 40)).t()  # transposed
    feats[3] = 0
    w = (torch.rand(2, 9, 2) * 6).requires_grad_()
    got = circuit_c.circuit("amplitude_raw", feats, w)
    got.sum().backward()
    got_grad, w.grad = w.grad.clone(), None
    from vkd_policy.heads import make_head
    state = make_head("amplitude", 2).circuit_inputs(feats)
    want = fused.amplitude_circuit_torch(state, w)
    want.sum().backward()
    torch.testing.assert_close(got, want, atol=5e-5, rtol=0)
    torch.testing.assert_close(got_grad, w.grad, atol=5e-4, rtol=0)


# ----------------------------------------------------------------------------- circuit: threads and fork
def test_concurrent_forward_backward_on_python_threads_equal_serial_calls(monkeypatch):
    """The saved-state buffer pool is shared by every thread: with thread switches forced often and
    small batches (so threads meet in the pool's Python code, not only in C), concurrent training steps
    of different dtypes and sizes must give the serial results exactly."""
    monkeypatch.setattr(circuit_c, "THREADS", 1)
    jobs = []
    for i in range(8):
        g = torch.Generator().manual_seed(100 + i)
        dtype = torch.float64 if i % 2 else torch.float32
        kind = "angle" if i % 3 else "amplitude"
        n = 3 + i % 4
        batch = 1 + 13 * i
        x = torch.rand(batch, n if kind == "angle" else 2 ** n, generator=g, dtype=dtype)
        if kind == "amplitude":
            x = torch.nn.functional.normalize(x, dim=1)
        jobs.append((kind, x, torch.rand(2, n, 2, generator=g, dtype=dtype) * 6))

    def step(job):
        kind, x, w = job
        w = w.clone().requires_grad_()
        x = x.clone().requires_grad_()
        out = circuit_c.circuit(kind, x, w)
        (out * out).sum().backward()
        return out.detach(), w.grad, x.grad

    serial = [step(job) for job in jobs]
    failures: list[str] = []

    def worker(j: int):
        try:
            for r in range(150):
                i = (j * 3 + r) % len(jobs)
                for got, want in zip(step(jobs[i]), serial[i]):
                    if not torch.equal(got, want):
                        failures.append(f"job {i} differs")
                        return
        except Exception as error:  # noqa: BLE001 (reported below)
            failures.append(f"{type(error).__name__}: {error}")

    before = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=worker, args=(j,)) for j in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
    finally:
        sys.setswitchinterval(before)
    assert not failures, failures[:5]


def test_concurrent_backward_passes_of_one_retained_graph_keep_the_saved_states():
    """Threads running backward through one graph all read its saved states: the buffer may go back to
    the pool only after the last, else another thread's forward pass overwrites it mid-read."""
    torch.manual_seed(14)
    x = torch.rand(12000, 8)
    w = (torch.rand(2, 8, 2) * 6).requires_grad_()
    want = torch.autograd.grad(circuit_c.circuit("angle", x, w).sum(), w)[0]
    stop, failures = threading.Event(), []

    def churn():  # forward passes that take buffers from the pool and write them (never returned)
        junk = torch.rand(12000, 8) * 5
        wj = w.detach().clone().requires_grad_()
        while not stop.is_set():
            circuit_c.circuit("angle", junk, wj)

    churners = [threading.Thread(target=churn) for _ in range(2)]
    for t in churners:
        t.start()
    try:
        for _ in range(6):
            out = circuit_c.circuit("angle", x, w)
            start = threading.Barrier(3)
            results = []

            def backward():
                start.wait()
                results.append(torch.autograd.grad(out.sum(), w, retain_graph=True)[0])

            readers = [threading.Thread(target=backward) for _ in range(3)]
            for t in readers:
                t.start()
            for t in readers:
                t.join()
            failures += [float((got - want).abs().max()) for got in results if not torch.equal(got, want)]
    finally:
        stop.set()
        for t in churners:
            t.join()
    assert not failures, failures


def test_the_buffer_pool_is_taken_under_its_lock():
    """Under CPython's GIL the pool's check-and-pop has no thread switch inside it, so the race the
    lock prevents (two threads popping one slot) cannot be provoked from outside: check the lock
    is taken. A forward pass that keeps states waits while another thread holds the pool's lock."""
    done = threading.Event()
    x, w = torch.rand(40, 8), (torch.rand(2, 8, 2)).requires_grad_()

    def forward():
        circuit_c.circuit("angle", x, w)
        done.set()

    with circuit_c._POOL:
        t = threading.Thread(target=forward)
        t.start()
        assert not done.wait(0.3)  # blocked on the pool
    t.join(timeout=30)
    assert done.is_set()


FORK_WHILE_BUSY = r'''
import os, signal, sys, threading, time, warnings
warnings.simplefilter("ignore", DeprecationWarning)  # fork with threads: that is the point here
import torch
from vkd_policy import circuit_c

circuit_c.THREADS = 2
torch.manual_seed(0)
x, w = torch.rand(3000, 8), torch.rand(2, 8, 2) * 6
small = torch.rand(100, 8)
want = circuit_c.circuit("angle", small, w)  # the parent's workers exist from here on
stop = threading.Event()
calls = [0]

def busy():  # multi-threaded kernel calls, back to back: a fork almost always lands inside one
    wr = w.clone().requires_grad_()
    while not stop.is_set():
        circuit_c.circuit("angle", x, wr).sum().backward()
        calls[0] += 1

thread = threading.Thread(target=busy)
thread.start()
while calls[0] < 2:
    time.sleep(0.01)
children = []
for _ in range(15):
    time.sleep(0.02)
    pid = os.fork()
    if pid == 0:  # the child: a kernel call on two threads of its own, then exit
        try:
            ok = torch.equal(circuit_c.circuit("angle", small, w), want)
            wr = w.clone().requires_grad_()
            circuit_c.circuit("angle", small, wr).sum().backward()
            os._exit(0 if ok and wr.grad is not None else 3)
        except BaseException:
            os._exit(4)
    children.append(pid)
stop.set()
thread.join()
deadline = time.monotonic() + 60
status = {}
while len(status) < len(children) and time.monotonic() < deadline:
    for pid in children:
        if pid not in status:
            done, code = os.waitpid(pid, os.WNOHANG)
            if done:
                status[pid] = code
    time.sleep(0.05)
hung = [pid for pid in children if pid not in status]
for pid in hung:
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
failed = [os.waitstatus_to_exitcode(c) for c in status.values() if os.waitstatus_to_exitcode(c) != 0]
print(f"hung {len(hung)} failed {failed} parent calls {calls[0]}")
sys.exit(0 if not hung and not failed else 1)
'''


def test_fork_while_another_thread_is_inside_a_multi_threaded_kernel_call():
    """15 children forked while a multi-threaded kernel call runs on another thread: each makes its own
    kernel call (on two threads) and exits 0; none may hang on a lock the parent's thread held."""
    out = _survived(_python(FORK_WHILE_BUSY, timeout=240))
    assert "hung 0 failed []" in out


# ----------------------------------------------------------------------------- raster: bad arguments
BAD_RASTER_CALLS = r'''
import json, re
import numpy as np
from vkd_env import raster
from vkd_env.render import FastRenderer

r = raster.load()
assert r is not None, "the raster library did not build"
cart = FastRenderer("cartpole")
acro = FastRenderer("acrobot")
c, a = cart._c, acro._c
out = lambda n: np.empty((n, 84, 84), np.uint8)
st4 = np.zeros((3, 4))
sc = cart.scene
def cp(states=st4, o=None, sprite=None, radius=None, canvas=None, values=(sc.CART, sc.POLE, sc.AXLE)):
    o = out(len(states)) if o is None else o
    r.cartpole(c.canvas if canvas is None else canvas, states, c.sprite if sprite is None else sprite,
               c.radius if radius is None else radius, *values, o)
def canvas(**change):
    res = sc.resizer
    args = dict(w=res.w, h=res.h, background=np.ascontiguousarray(res.background[::-1]), cols=res.cj,
                col_weights=res.cw, rows=np.ascontiguousarray(res.ri), row_weights=np.ascontiguousarray(res.rw),
                frame_background=np.ascontiguousarray(res.bg_float), norm=float(res.norm))
    args.update(change)
    return r.canvas(**args)
closed = canvas(); closed.close()
res = sc.resizer
cases = {
    # the review's finding: the state width is the stride, unchecked
    "cartpole states 2 wide": (lambda: cp(np.zeros((3, 2))), r"at least 4"),
    "acrobot states 1 wide": (lambda: r.acrobot(a.canvas, np.zeros((3, 1)), a.sprite, a.radius, 1.0, 2.0, out(3)), r"at least 2"),
    "states 1-d": (lambda: cp(np.zeros(4)), r"2 dimensions"),
    "states float32": (lambda: cp(np.zeros((3, 4), np.float32)), r"float64"),
    "states transposed": (lambda: cp(np.zeros((4, 3)).T), r"C-contiguous"),
    "states NaN": (lambda: cp(np.array([[np.nan, 0, 0, 0]])), r"finite"),
    "states infinite angle": (lambda: r.acrobot(a.canvas, np.array([[np.inf, 0.0]]), a.sprite, a.radius, 1.0, 2.0, out(1)), r"finite"),
    "cart position past the int range": (lambda: cp(np.array([[3e9, 0, 0, 0]])), r"cart positions"),
    "states a list": (lambda: cp([[0.0] * 4]), r"numpy array"),
    "out too few frames": (lambda: cp(st4, out(2)), r"\(3, 84, 84\)"),
    "out wrong dtype": (lambda: cp(st4, np.empty((3, 84, 84), np.float64)), r"uint8"),
    "out 64x64": (lambda: cp(st4, np.empty((3, 64, 64), np.uint8)), r"\(3, 84, 84\)"),
    "out read-only": (lambda: cp(st4, np.broadcast_to(np.empty((1, 84, 84), np.uint8), (3, 84, 84))), r"C-contiguous|writable"),
    "sprite for another radius": (lambda: cp(sprite=np.zeros((5, 5))), r"shape"),
    "sprite values past 1": (lambda: cp(sprite=np.full_like(c.sprite, 2.0)), r"\[0.0, 1.0\]"),
    "negative radius": (lambda: cp(radius=-1), r"radius"),
    "huge radius": (lambda: cp(radius=10 ** 6), r"radius"),
    "float radius": (lambda: cp(radius=5.0), r"int"),
    "colour NaN": (lambda: cp(values=(float("nan"), 1.0, 1.0)), r"finite"),
    "closed canvas": (lambda: cp(canvas=closed), r"closed"),
    "not a canvas": (lambda: cp(canvas=12345), r"Canvas"),
    "canvas without the track row": (lambda: cp(canvas=canvas(h=50, background=np.zeros((50, res.w)),
                                                              rows=np.zeros(50, np.int32), row_weights=np.ones(50))), r"track"),
    "canvas background wrong shape": (lambda: canvas(background=np.zeros((10, 10))), r"background.*\(400, 600\)"),
    "canvas table past the frame": (lambda: canvas(cols=np.full(res.w, 84, np.int32)), r"cols.*\[0, 83\]"),
    "canvas table wrong length": (lambda: canvas(cols=res.cj[:-1]), r"cols.*\(600,\)"),
    "canvas table int64": (lambda: canvas(cols=res.cj.astype(np.int64)), r"int32"),
    "canvas weights negative": (lambda: canvas(row_weights=-np.ones(res.h)), r"row_weights"),
    "canvas zero width": (lambda: canvas(w=0), r"w"),
    "canvas huge": (lambda: canvas(w=10 ** 6), r"w"),
    "canvas norm 0": (lambda: canvas(norm=0.0), r"norm"),
    "canvas frame background NaN": (lambda: canvas(frame_background=np.full((84, 84), np.nan)), r"finite"),
    "renderer NaN state": (lambda: cart.frames(np.array([[np.nan, 0, 0, 0]])), r"finite|NaN"),
    "renderer short state": (lambda: cart.frame([0.0, 0.0]), r"at least 4"),
}
def reset():
    pass
''' + REPORT_CASES


def test_bad_raster_arguments_raise_clear_errors_never_crash():
    report = json.loads(_survived(_python(BAD_RASTER_CALLS)).strip().splitlines()[-1])
    bad = {k: v for k, v in report.items() if v != "ok"}
    assert not bad, bad


def assert_frames_match_numpy(got: np.ndarray, want: np.ndarray, exact: bool) -> None:
    """The C rasteriser's frames against the numpy path's: the same up to INTER_AREA rounding (a few
    pixels 1 grey level apart, as in test_envs' fidelity test); the numpy path itself: exactly."""
    assert got.shape == want.shape and got.dtype == want.dtype == np.uint8
    diff = np.abs(got.astype(int) - want.astype(int))
    if exact:
        assert diff.max(initial=0) == 0
    else:
        assert diff.max(initial=0) <= 1 and (diff > 0).mean() < 2e-3, (diff.max(initial=0), (diff > 0).mean())


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_c_raster_equals_numpy_for_unusual_but_valid_states(env):
    fast, ref = FastRenderer(env), FastRenderer(env, kernels="numpy")
    assert fast.kernels.name == "c"
    rng = np.random.default_rng(3)
    states = rng.uniform(-2, 2, size=(12, 4 if env == "cartpole" else 6))
    if env == "cartpole":
        states[:4, 0] = [-50.0, 50.0, 1e8, -1e8]  # far off-screen (C: clamped): the empty track in both
        np.testing.assert_array_equal(fast.frames(states[:4]), np.stack([ref.scene.frame(s) for s in states[:4]]))
    want = np.stack([ref.scene.frame(s) for s in states])
    first = fast.frames(states)
    assert_frames_match_numpy(first, want, exact=False)
    wide = np.concatenate([states, rng.normal(size=(12, 3))], axis=1)  # extra columns: ignored
    for batch, rows in ((states[::-1], slice(None, None, -1)), (np.asfortranarray(states), slice(None)),
                        (wide, slice(None)), (states[::3], slice(None, None, 3)), (list(map(list, states)), slice(None))):
        np.testing.assert_array_equal(fast.frames(batch), first[rows])  # any layout: the same frames
    assert fast.frames(states[:0]).shape == (0, 84, 84)
    np.testing.assert_array_equal(fast.frame(states[5]), first[5])


# ----------------------------------------------------------------------------- the build cache
@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty cache of this test's own, no library loaded yet in this process, no warning given."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("VKD_CACHE", str(cache))
    monkeypatch.setattr(cbuild, "_WARNED", set())
    monkeypatch.setattr(cbuild, "_IDENTITY", {})
    monkeypatch.setattr(raster, "_LIB", [])
    monkeypatch.setattr(circuit_c, "_LIB", [])
    monkeypatch.delenv("VKD_RASTER", raising=False)
    monkeypatch.delenv("VKD_FUSED", raising=False)
    return cache


def _load_raster():
    """(the raster library or None, the NativeFallbackWarnings given meanwhile)"""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lib = raster.load()
    return lib, [str(w.message) for w in caught if issubclass(w.category, cbuild.NativeFallbackWarning)]


STATES = np.array([[0.3, 0.0, 0.1, 0.0], [-1.2, 0.0, -0.2, 0.0], [2.0, 0.0, 0.5, 0.0]])


def _frames_equal_numpy(lib) -> None:
    """Frames from a renderer made now (the C path if lib loaded, else numpy) equal the numpy path's."""
    fast = FastRenderer("cartpole")
    assert fast.kernels.name == ("c" if lib is not None else "numpy")
    want = np.stack([FastRenderer("cartpole", kernels="numpy").frame(s) for s in STATES])
    assert_frames_match_numpy(fast.frames(STATES), want, exact=lib is None)


def _only_so(directory: Path) -> list[Path]:
    return sorted(directory.iterdir()) if directory.is_dir() else []


def test_a_fresh_cache_builds_once_privately_and_warns_nothing(fresh_cache):
    lib, warned = _load_raster()
    assert lib is not None and warned == []
    files = _only_so(fresh_cache)
    assert len(files) == 1 and files[0].suffix == ".so"  # no temporary files left
    assert stat.S_IMODE(fresh_cache.stat().st_mode) == 0o700
    assert stat.S_IMODE(files[0].stat().st_mode) & 0o022 == 0
    _frames_equal_numpy(lib)
    raster._LIB.clear()
    before = files[0].stat().st_mtime_ns
    lib, warned = _load_raster()  # from the cache: not rebuilt
    assert lib is not None and warned == [] and files[0].stat().st_mtime_ns == before


def test_the_cache_key_names_the_machine_the_compiler_the_flags_and_the_source(monkeypatch):
    cc = ["cc"]
    base = cbuild.cache_key(b"int f;", ("-O3",), cc, "gcc 12.2.0")
    assert cbuild.cache_key(b"int f;", ("-O3",), cc, "gcc 12.2.0") == base
    assert cbuild.cache_key(b"int g;", ("-O3",), cc, "gcc 12.2.0") != base
    assert cbuild.cache_key(b"int f;", ("-O2",), cc, "gcc 12.2.0") != base
    assert cbuild.cache_key(b"int f;", ("-O3",), cc, "gcc 13.1.0") != base
    assert cbuild.cache_key(b"int f;", ("-O3",), ["clang"], "gcc 12.2.0") != base
    monkeypatch.setattr(cbuild.platform, "machine", lambda: "riscv64")
    assert cbuild.cache_key(b"int f;", ("-O3",), cc, "gcc 12.2.0") != base
    native = cbuild.cache_key(b"int f;", ("-march=native",), cc, "gcc 12.2.0")
    monkeypatch.setattr(cbuild, "_cpu_flags", lambda: "flags: other")
    assert cbuild.cache_key(b"int f;", ("-march=native",), cc, "gcc 12.2.0") != native
    # the identity is the compiler's own first --version line
    assert cbuild.compiler_identity(cbuild.compiler()) == subprocess.run(
        [*cbuild.compiler(), "--version"], capture_output=True, text=True).stdout.splitlines()[0].strip()


def _cached_raster(cache: Path) -> Path:
    """The raster library built at its cache name, not loaded by this process (the dynamic loader
    hands out a library it has loaded by its path again, whatever the file holds now)."""
    cache.mkdir(mode=0o700, exist_ok=True)
    path = cbuild.cache_path(raster.SOURCE_BYTES, "vkd_raster", ("-O3",))
    cbuild._compile(cbuild.compiler(), raster.SOURCE_BYTES, ("-O3",), path)
    return path


def test_a_corrupt_cached_library_is_rebuilt_with_one_warning(fresh_cache):
    path = _cached_raster(fresh_cache)
    path.unlink()
    path.write_bytes(b"\x00garbage, not an ELF file\n" * 200)  # written at the cache's own name
    lib, warned = _load_raster()
    assert lib is not None and len(warned) == 1, warned
    assert "was not loaded" in warned[0] and "ELF" in warned[0] and "rebuilt" in warned[0]
    assert path.read_bytes()[:4] == b"\x7fELF"
    _frames_equal_numpy(lib)


def _fake_cc(tmp_path: Path, version: str = "fakecc 1.0", error: str = "fakecc: error: this compiler is broken") -> str:
    script = tmp_path / "fakecc"
    script.write_text(f'#!/bin/sh\nif [ "$1" = --version ]; then echo "{version}"; exit 0; fi\n'
                      f'echo "{error}" >&2\nexit 1\n')
    script.chmod(0o755)
    return str(script)


def test_a_compile_failure_falls_back_with_the_compilers_error_once(fresh_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("CC", _fake_cc(tmp_path))
    lib, warned = _load_raster()
    assert lib is None and len(warned) == 1, warned
    assert "compiling failed" in warned[0] and "this compiler is broken" in warned[0]
    assert "pure numpy/torch path" in warned[0]
    assert _only_so(fresh_cache) == []  # no temporary files left
    raster._LIB.clear()
    lib, warned = _load_raster()  # once per process and library
    assert lib is None and warned == []
    _frames_equal_numpy(lib)
    # the circuit kernels: the same fallback, to the torch simulation
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert circuit_c.library() is None
        torch.manual_seed(0)
        x, w = torch.rand(9, 8), (torch.rand(2, 8, 2) * 6).requires_grad_()
        got = fused.angle_circuit(x, w)
        with pytest.raises(RuntimeError, match="not available"):  # the direct entry says where to go
            circuit_c.circuit("angle", x, w)
    circuit_warnings = [str(c.message) for c in caught if issubclass(c.category, cbuild.NativeFallbackWarning)]
    assert len(circuit_warnings) == 1 and "vkd_circuit" in circuit_warnings[0]
    want = fused.angle_circuit_torch(x, w)
    assert torch.equal(got, want)


def test_a_compile_error_in_the_source_is_reported(fresh_cache):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert cbuild.load(b"int broken( {", "vkd_test_broken") is None
    messages = [str(c.message) for c in caught if issubclass(c.category, cbuild.NativeFallbackWarning)]
    assert len(messages) == 1 and "error" in messages[0] and "vkd_test_broken" in messages[0]


def test_a_compiler_that_does_not_run_falls_back_once(fresh_cache, monkeypatch):
    monkeypatch.setenv("CC", "false")
    lib, warned = _load_raster()
    assert lib is None and len(warned) == 1 and "does not run" in warned[0], warned
    _frames_equal_numpy(lib)


def test_a_cache_dir_writable_by_others_is_not_loaded_from(fresh_cache):
    fresh_cache.mkdir()
    fresh_cache.chmod(0o777)
    lib, warned = _load_raster()
    assert lib is not None and len(warned) == 1, warned  # built in a private directory instead
    assert "writable by group or others" in warned[0] and "private temporary directory" in warned[0]
    assert _only_so(fresh_cache) == []  # nothing written to, nothing loaded from, the shared directory
    _frames_equal_numpy(lib)


@pytest.mark.parametrize("defect", ["group-writable", "other owner", "symlink"])
def test_a_cached_library_that_is_not_safely_ours_is_replaced(fresh_cache, tmp_path, defect):
    path = _cached_raster(fresh_cache)
    if defect == "group-writable":
        path.chmod(0o775)
    elif defect == "other owner":
        if os.getuid() != 0:
            pytest.skip("only root can give a file to another user")
        os.chown(path, 12345, 12345)
    else:
        elsewhere = tmp_path / "elsewhere.so"
        shutil.copy(path, elsewhere)
        path.unlink()
        path.symlink_to(elsewhere)
    lib, warned = _load_raster()
    assert lib is not None and len(warned) == 1, warned
    reason = {"group-writable": "writable by group or others", "other owner": "owned by uid 12345",
              "symlink": "not a regular file"}[defect]
    assert reason in warned[0] and "rebuilt" in warned[0]
    st = os.lstat(path)
    assert stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid() and st.st_mode & 0o022 == 0
    _frames_equal_numpy(lib)


READ_ONLY_HOME = r'''
import json, os, tempfile, warnings
import numpy as np
if os.environ.get("TEST_TEMPDIR"):  # no fallback to /tmp (as tempfile does where $TMPDIR is unusable)
    tempfile.tempdir = os.environ["TEST_TEMPDIR"]
warnings.simplefilter("always")
from vkd_env import cbuild
from vkd_env.render import FastRenderer
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    fast = FastRenderer("cartpole")
    fast2 = FastRenderer("cartpole")  # a second renderer: no second warning
states = np.array([[0.3, 0.0, 0.1, 0.0], [-1.2, 0.0, -0.2, 0.0]])
want = np.stack([FastRenderer("cartpole", kernels="numpy").frame(s) for s in states])
diff = max(np.abs(f.frames(states).astype(int) - want).max() for f in (fast, fast2))
print(json.dumps({"kernels": fast.kernels.name,
                  "warnings": [str(c.message) for c in caught if issubclass(c.category, cbuild.NativeFallbackWarning)],
                  "equal": bool(diff == 0 or (diff <= 1 and fast.kernels.name == "c"))}))
'''


def _read_only(path: Path) -> list[str]:
    """A command prefix that runs a command with ``path`` read-only (root: a read-only bind mount in a
    private mount namespace, as chmod does not stop root; others: chmod)."""
    if os.getuid() != 0:
        for p in [path, *path.rglob("*")]:
            p.chmod(p.stat().st_mode & ~0o222)
        return []
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-m", "sh", "-c", f"mount --bind {path} {path} && mount -o remount,bind,ro {path} {path}"],
            capture_output=True).returncode != 0:
        pytest.skip("no way to make a read-only directory as root here (unshare/mount)")
    return ["unshare", "-m", "sh", "-c", f'mount --bind {path} {path} && mount -o remount,bind,ro {path} {path} '
            f'&& exec "$0" "$@"']


@pytest.mark.parametrize("cache_exists", [False, True])
def test_a_read_only_home_still_renders_with_one_warning(tmp_path, cache_exists):
    """A robot's read-only $HOME: the cache can be neither made nor written; the renderer still starts
    (built in a private temporary directory) with one warning, frames equal to the numpy path's."""
    home = tmp_path / "home"
    (home / ".cache" / "vkd" if cache_exists else home).mkdir(parents=True)
    if cache_exists:
        for p in (home / ".cache", home / ".cache" / "vkd"):
            p.chmod(0o700)
    full = {k: v for k, v in os.environ.items() if k not in ("VKD_CACHE", "VKD_RASTER")}
    full.update({"HOME": str(home), "TMPDIR": str(tmp_path)})
    proc = subprocess.run([*_read_only(home), sys.executable, "-c", READ_ONLY_HOME], capture_output=True,
                          text=True, timeout=180, env=full)
    report = json.loads(_survived(proc).strip().splitlines()[-1])
    assert report["equal"], report
    assert len(report["warnings"]) == 1, report
    reason = "not writable" if cache_exists else "cannot be created"
    assert reason in report["warnings"][0] and "private temporary directory" in report["warnings"][0]
    assert report["kernels"] == "c"


def test_a_read_only_home_and_temp_dir_fall_back_to_numpy_with_one_warning(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    full = {k: v for k, v in os.environ.items() if k not in ("VKD_CACHE", "VKD_RASTER")}
    full.update({"HOME": str(home), "TMPDIR": str(home), "TEST_TEMPDIR": str(home)})
    proc = subprocess.run([*_read_only(home), sys.executable, "-c", READ_ONLY_HOME], capture_output=True,
                          text=True, timeout=180, env=full)
    report = json.loads(_survived(proc).strip().splitlines()[-1])
    assert report["equal"] and report["kernels"] == "numpy", report
    assert len(report["warnings"]) == 1 and "pure numpy/torch path" in report["warnings"][0], report


def test_no_home_directory_at_all_is_a_warning_not_a_crash(fresh_cache, monkeypatch):
    monkeypatch.delenv("VKD_CACHE")
    monkeypatch.setattr(cbuild.Path, "home", classmethod(lambda cls: (_ for _ in ()).throw(RuntimeError("no home"))))
    lib, warned = _load_raster()
    assert lib is not None and len(warned) == 1 and "VKD_CACHE" in warned[0], warned
    _frames_equal_numpy(lib)
