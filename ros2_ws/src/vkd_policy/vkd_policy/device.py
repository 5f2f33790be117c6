"""Device models: the VQC heads on IBM's fake backends, the calibration snapshots that ship in
``qiskit_ibm_runtime.fake_provider`` (``FakeTorino``, ``FakeManilaV2``, ...; :func:`device_names`), offline.

Two routes to a head's <Z_q> on a device model, both from the same calibration:

* **reference** (:func:`reference_expectations`): the head's circuit (:func:`head_circuit`, the circuit of
  :func:`vkd_policy.heads.circuit` in Qiskit) transpiled to the backend (layout, SWAP routing on its coupling
  map, its native gates) and run with shots on ``qiskit-aer`` with the backend's own noise model
  (``NoiseModel.from_backend``: per gate a depolarising error and T1/T2 relaxation for the gate's duration, per
  qubit a readout error). The angle head runs through the ``pennylane-qiskit`` device ``qiskit.remote`` whose
  backend is ``AerSimulator.from_backend`` (its transpiled circuit is :func:`transpile_head`'s, tested); the
  amplitude head runs its transpiled circuit on that AerSimulator directly (pennylane-qiskit 0.45.0 cannot
  convert a barrier and turns the embedding into ``Initialize``: :func:`reference_expectations`). The older
  ``qiskit.aer`` device is impractical for both: it transpiles with ``routing_method="none"``, so a ring of
  CNOTs cannot be placed on a heavy-hex coupling map at all. :func:`exact_reference` is the same transpiled
  circuit and noise model on aer's density-matrix method, without shots: the exact value the shots estimate.
* Transpilation uses optimization level 1 by default (:data:`OPTIMIZATION_LEVEL`): in qiskit 2.3.0 levels 2
  and 3 re-synthesise 2-qubit blocks (``UnitarySynthesis`` in the translation stage) into a circuit that is
  not the head's (noiseless <Z> off by up to 0.018 for the angle head on FakeTorino); level 1 is exact (1e-15).
* **fast** (:func:`effective_model`, then :func:`vkd_policy.noise.expectations`): the density-matrix simulator
  of :mod:`vkd_policy.noise` with a :class:`~vkd_policy.noise.LocalNoiseModel` derived from the transpiled
  circuit: each logical wire's readout error is that of the physical qubit it is measured on; each CNOT of
  the rings carries the error and relaxation of the coupler it ran on, in the native gate's frame; each SWAP
  routing inserted gives the wires it moves its exact channel on them; each wire's 1-qubit gate errors (the
  native ``sx``/``x`` gates on the physical qubits it visited) are spread over its 1-qubit gates; for the
  amplitude head, the whole compiled state preparation (hundreds of CZs on hardware) becomes one per-wire
  channel after the embedding. Per physical gate the channels are exactly aer's (:func:`gate_channel`); what
  is approximate is moving them to the logical circuit's places (docs/hardware.md measures it).

Everything here imports qiskit lazily: the rest of vkd works without it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from vkd_env.errors import VkdError

DEFAULT_DEVICE = "FakeTorino"
OPTIMIZATION_LEVEL = 1  # levels 2 and 3 of qiskit 2.3.0 change these circuits (docs/hardware.md); 1 is exact
QUBITS = {"angle": 8, "amplitude": 9}
EMBEDDING_BARRIER = "vkd:embedding"  # marks the end of the amplitude head's state preparation in the circuit
ONE_QUBIT_GATES = {"angle": 5, "amplitude": 4}  # the logical circuit's 1-qubit gates per wire (angle: its embedding RY)
_MISSING = ("device models need qiskit, qiskit-aer, qiskit-ibm-runtime and pennylane-qiskit",
            "pip install -r requirements.txt (they are pinned there)")


# ----------------------------------------------------------------------------- device models by name

def _fake_provider():
    try:
        from qiskit_ibm_runtime import fake_provider
        from qiskit_ibm_runtime.fake_provider.fake_backend import FakeBackendV2
    except ImportError:
        raise VkdError(*_MISSING) from None
    return fake_provider, FakeBackendV2


@lru_cache(maxsize=None)
def device_names() -> tuple[str, ...]:
    """The fake backends of ``qiskit_ibm_runtime.fake_provider`` (class names, sorted)."""
    provider, base = _fake_provider()
    return tuple(sorted(name for name, cls in vars(provider).items()
                        if name.startswith("Fake") and isinstance(cls, type) and issubclass(cls, base) and cls is not base))


def _key(name: str) -> str:
    key = name.strip().lower().replace("_", "").replace("-", "")
    key = key[4:] if key.startswith("fake") else key
    return key[:-2] if key.endswith("v2") else key


def resolve(name: str) -> str:
    """The class name for ``name`` (``FakeTorino``, ``torino``, ``fake_torino``, ``FakeManilaV2``, ``manila``:
    case, underscores, the ``Fake`` prefix and the ``V2`` suffix do not matter); an unknown name is a VkdError
    listing the available ones."""
    names = device_names()
    by_key = {_key(n): n for n in names}
    found = by_key.get(_key(str(name))) if str(name).strip() else None
    if found is None:
        raise VkdError(f"unknown device model {name!r}",
                       f"use one of the {len(names)} fake backends of qiskit_ibm_runtime.fake_provider: {', '.join(names)}")
    return found


@lru_cache(maxsize=None)
def load_backend(name: str):
    """The fake backend (its calibration snapshot ships in qiskit-ibm-runtime; nothing is fetched)."""
    provider, _ = _fake_provider()
    return getattr(provider, resolve(name))()


def check_fits(backend, kind: str) -> None:
    """A VkdError unless the backend has at least the head's qubits."""
    n = _qubits(kind)
    if backend.num_qubits < n:
        raise VkdError(f"device model {type(backend).__name__} has {backend.num_qubits} qubits; "
                       f"the {kind} head's circuit needs {n}",
                       f"pick a device model with at least {n} qubits, e.g. {DEFAULT_DEVICE} (133)")


def _qubits(kind: str) -> int:
    if kind not in QUBITS:
        raise VkdError(f"head {kind!r} has no circuit", "device models are for the VQC heads: angle or amplitude")
    return QUBITS[kind]


# ----------------------------------------------------------------------------- the head's circuit in Qiskit

def _array(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def head_circuit(kind: str, inputs, weights, measure: bool = True):
    """The head's circuit (:func:`vkd_policy.heads.circuit`) as a Qiskit ``QuantumCircuit`` for one sample's circuit
    inputs (angles [n], or the normalised state [2^n]) and weights [2, n, 2].

    Wire q is Qiskit qubit q; PennyLane's wire 0 is the most significant bit of a basis index and Qiskit's
    qubit 0 the least, so the state preparation goes on the qubits in reverse order (as pennylane-qiskit
    converts it). The amplitude embedding is a ``StatePreparation`` (no resets: qubits start in |0>) followed
    by a barrier labelled ``vkd:embedding``, which keeps the compiled preparation apart from the variational
    block (its cost is reported on its own). ``measure``: measure qubit q into clbit q."""
    from qiskit import QuantumCircuit
    from qiskit.circuit.library import StatePreparation

    n = _qubits(kind)
    x, w = _array(inputs), _array(weights)
    if w.shape != (2, n, 2):
        raise ValueError(f"weights must have shape (2, {n}, 2), got {w.shape}")
    qc = QuantumCircuit(n, n) if measure else QuantumCircuit(n)
    if kind == "angle":
        if x.shape != (n,):
            raise ValueError(f"angle inputs must have shape ({n},), got {x.shape}")
        for q in range(n):
            qc.ry(float(x[q]), q)
    else:
        if x.shape != (2 ** n,):
            raise ValueError(f"amplitude inputs must have shape ({2 ** n},), got {x.shape}")
        qc.append(StatePreparation(x / np.linalg.norm(x)), list(reversed(range(n))))
        qc.barrier(label=EMBEDDING_BARRIER)
    for layer in range(w.shape[0]):
        for q in range(n):
            qc.ry(float(w[layer, q, 0]), q)
            qc.rz(float(w[layer, q, 1]), q)
        for q in range(n):
            qc.cx(q, (q + 1) % n)
    if measure:
        qc.measure(range(n), range(n))
    return qc


def _pennylane_operations(kind: str, inputs, weights, barrier: bool = True) -> list:
    """The head's PennyLane operations (heads.circuit); ``barrier``: the same barrier after the amplitude embedding."""
    import pennylane as qml

    from vkd_policy.heads import circuit

    n = _qubits(kind)
    with qml.queuing.AnnotatedQueue() as queue:
        circuit(kind, n)(_array(inputs), _array(weights))
    ops = list(qml.tape.QuantumScript.from_queue(queue).operations)
    if kind == "amplitude" and barrier:
        ops.insert(1, qml.Barrier(wires=range(n)))
    return ops


def random_inputs(kind: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A generic sample (inputs, weights), as a head makes them: angles pi*tanh(z) or normalised ReLU features,
    weights uniform in [0, 2pi). What ``vkd resources`` transpiles."""
    rng = np.random.default_rng(seed)
    n = _qubits(kind)
    if kind == "angle":
        x = math.pi * np.tanh(rng.normal(size=n))
    else:
        x = np.maximum(rng.normal(size=2 ** n), 0.0)
        x = x / max(np.linalg.norm(x), 1e-12)
    return x, rng.uniform(0, 2 * math.pi, size=(2, n, 2))


# ----------------------------------------------------------------------------- transpiling

@dataclass
class Transpiled:
    """A head's circuit transpiled to a device model, with what the fast route needs from the routing."""

    kind: str
    device: str
    circuit: object  # the transpiled QuantumCircuit (native gates, physical qubits)
    routed: object  # the circuit right after routing (logical gates + SWAPs), on the same physical qubits
    initial: list  # logical wire -> physical qubit at the start
    measured: list  # logical wire -> physical qubit it is measured on
    swaps: int  # SWAPs routing inserted (all of them, the state preparation's included)
    seed: int
    optimization_level: int
    swaps_preparation: int = 0


def _capture_pass():
    from qiskit.converters import dag_to_circuit
    from qiskit.transpiler.basepasses import AnalysisPass

    class Capture(AnalysisPass):
        """Keeps the circuit and layout right after routing (a post_routing hook: it changes nothing)."""

        def run(self, dag):
            self.circuit = dag_to_circuit(dag)
            self.layout = self.property_set["layout"].copy()

    return Capture()


def transpile_head(kind: str, inputs, weights, device: str = DEFAULT_DEVICE, seed: int = 0,
                   optimization_level: int = OPTIMIZATION_LEVEL) -> Transpiled:
    """The head's circuit transpiled to ``device`` by Qiskit's preset pass manager (the same as
    ``transpile(circuit, backend, optimization_level=..., seed_transpiler=seed)``), keeping the routed circuit."""
    from qiskit.transpiler import PassManager, generate_preset_pass_manager

    backend = load_backend(device)
    check_fits(backend, kind)
    pm = generate_preset_pass_manager(optimization_level=optimization_level, backend=backend, seed_transpiler=seed)
    capture = _capture_pass()
    pm.post_routing = PassManager([capture])
    out = pm.run(head_circuit(kind, inputs, weights))
    final = out.layout.initial_layout
    # the optimisation stage may move the whole circuit to other physical qubits (VF2PostLayout): relabel the
    # routed circuit's qubits to the final ones through the virtual qubit each holds
    relabel = {capture.layout[v]: final[v] for v in final.get_virtual_bits()}
    routed = capture.circuit
    from qiskit import QuantumCircuit

    moved = QuantumCircuit(routed.num_qubits, routed.num_clbits)
    for ins in routed.data:
        qubits = [moved.qubits[relabel.get(routed.find_bit(q).index, routed.find_bit(q).index)] for q in ins.qubits]
        clbits = [moved.clbits[routed.find_bit(c).index] for c in ins.clbits]
        moved.append(ins.operation, qubits, clbits)
    n = _qubits(kind)
    initial = [out.layout.initial_index_layout()[q] for q in range(n)]
    measured = [None] * n
    for ins in out.data:
        if ins.operation.name == "measure":
            measured[out.find_bit(ins.clbits[0]).index] = out.find_bit(ins.qubits[0]).index
    swaps = sum(1 for ins in moved.data if ins.operation.name == "swap")
    t = Transpiled(kind, resolve(device), out, moved, initial, measured, swaps, seed, optimization_level)
    if kind == "amplitude":
        before = _before_barrier(moved)
        t.swaps_preparation = sum(1 for i, ins in enumerate(moved.data) if ins.operation.name == "swap" and i in before)
    return t


def _before_barrier(circuit) -> set:
    """Indices (in ``circuit.data``) of the instructions before the ``vkd:embedding`` barrier: its ancestors in the
    circuit's DAG (``circuit.data`` is a topological order, so walking it backwards from the barrier and
    collecting every instruction on a wire that leads to it is the ancestor closure)."""
    data = circuit.data
    at = [i for i, ins in enumerate(data) if ins.operation.name == "barrier" and ins.operation.label == EMBEDDING_BARRIER]
    if not at:
        return set()
    wires = {circuit.find_bit(q).index for q in data[at[0]].qubits}
    out = set()
    for i in range(at[0] - 1, -1, -1):
        qs = {circuit.find_bit(q).index for q in data[i].qubits}
        if qs & wires:
            out.add(i)
            wires |= qs
    return out


# ----------------------------------------------------------------------------- the calibration, per gate

def _relaxation(t1, t2, duration: float) -> tuple[float, float]:
    """(gamma, lambda) of T1/T2 relaxation for ``duration``: AmplitudeDamping(gamma) then PhaseDamping(lambda),
    which is aer's thermal_relaxation_error at zero temperature (T2 capped at 2 T1, as aer does)."""
    if not duration:
        return 0.0, 0.0
    t1 = math.inf if t1 is None else t1
    t2 = 2 * t1 if t2 is None else min(t2, 2 * t1)
    gamma = -math.expm1(-duration / t1)
    lam = -math.expm1(-2 * duration / t2 + duration / t1)
    return gamma, max(lam, 0.0)


def gate_channel(target, name: str, qubits: tuple, gate_error: bool = True,
                 thermal_relaxation: bool = True) -> tuple[float, list]:
    """aer's channel after one physical gate (``NoiseModel.from_backend``): (f, [(gamma, lambda) per qubit]), with f
    the depolarising error's shrink factor (rho -> f rho + (1 - f) I/d) and each qubit's T1/T2 relaxation over the
    gate's duration. The depolarising strength is aer's: what, composed with the relaxation, gives the calibrated
    average gate error."""
    props = target[name].get(tuple(qubits)) if name in target else None
    if props is None:
        return 1.0, [(0.0, 0.0)] * len(qubits)
    duration = props.duration or 0.0
    relax = []
    for q in qubits:
        qp = target.qubit_properties[q] if target.qubit_properties else None
        relax.append(_relaxation(getattr(qp, "t1", None), getattr(qp, "t2", None), duration)
                     if thermal_relaxation else (0.0, 0.0))
    d = 2 ** len(qubits)
    f_pro = 1.0
    for gamma, lam in relax:  # process fidelity of amplitude + phase damping: (1 + (1-g) + 2 sqrt((1-g)(1-l))) / 4
        f_pro *= (2 - gamma + 2 * math.sqrt((1 - gamma) * (1 - lam))) / 4
    relax_fid = (d * f_pro + 1) / (d + 1)
    error = props.error
    depol = 0.0
    from qiskit.circuit import Gate

    if gate_error and error and error > 1 - relax_fid and isinstance(target.operation_from_name(name), Gate):
        error = min(error, d / (d + 1))
        depol = min(d * (error - (1 - relax_fid)) / (d * relax_fid - 1), d * d / (d * d - 1))
    return 1.0 - depol, relax


def readout_error(target, qubit: int) -> tuple[float, float]:
    """(p01, p10) = (P(read 1 | 0), P(read 0 | 1)) of a physical qubit, as aer's from_backend reads the target."""
    props = target["measure"].get((qubit,)) if "measure" in target else None
    if props is None:
        return 0.0, 0.0
    if hasattr(props, "prob_meas1_prep0") and hasattr(props, "prob_meas0_prep1"):
        return float(props.prob_meas1_prep0), float(props.prob_meas0_prep1)
    return float(props.error or 0.0), float(props.error or 0.0)


@lru_cache(maxsize=None)
def cnot_frame(device: str, control: int, target: int) -> tuple:
    """(U_a, U_b), the frame of a native CNOT's errors: the backend's translation writes CNOT(control, target) as
    (U_a (x) U_b) G (C (x) D) with G its native 2-qubit gate (CZ on Heron, ECR on Eagle, in the target's direction),
    and G's errors fall before U_a and U_b. Read off a CNOT transpiled alone at optimization level 0 (the same
    translation as any level), as nested tuples of complex numbers."""
    from qiskit import QuantumCircuit, transpile
    from qiskit.quantum_info import Operator

    qc = QuantumCircuit(2)
    qc.cx(0, 1)
    tc = transpile(qc, load_backend(device), initial_layout=[control, target], optimization_level=0)
    after = {control: QuantumCircuit(1), target: QuantumCircuit(1)}
    seen = False
    for ins in tc.data:
        qs = [tc.find_bit(q).index for q in ins.qubits]
        if len(qs) == 2:
            if seen:
                raise AssertionError(f"{device} writes a CNOT with more than one native 2-qubit gate")
            seen = True
        elif seen and len(qs) == 1 and qs[0] in after:
            after[qs[0]].append(ins.operation, [0])
    return tuple(tuple(tuple(complex(v) for v in row) for row in Operator(after[p]).data) for p in (control, target))


@lru_cache(maxsize=None)
def swap_transfer(device: str, first: int, second: int, gate_error: bool = True, thermal_relaxation: bool = True) -> dict:
    """What a SWAP on the coupler (first, second) does to the state it moves, exactly: the SWAP in the backend's
    native gates (its translation at optimization level 0), aer's channel after each native 2-qubit gate
    (:func:`gate_channel`; its 1-qubit gates' errors are counted with the other 1-qubit gates), reduced to the
    moving wire: {(from, to, partner): 4 x 4 Pauli transfer matrix}, partner "zero" (an unused qubit, |0>) or
    "mixed" (another wire, taken as maximally mixed)."""
    from qiskit import QuantumCircuit, transpile
    from qiskit.quantum_info import SuperOp
    from qiskit_aer.noise import amplitude_damping_error, depolarizing_error, phase_damping_error

    backend = load_backend(device)
    qc = QuantumCircuit(2)
    qc.swap(0, 1)
    tc = transpile(qc, backend, initial_layout=[first, second], optimization_level=0)
    local = {first: 0, second: 1}
    total = SuperOp(np.eye(16))
    for ins in tc.data:
        qs = tuple(tc.find_bit(q).index for q in ins.qubits)
        if ins.operation.name in ("barrier", "measure", "delay"):
            continue
        at = [local[q] for q in qs]
        total = total.compose(SuperOp(ins.operation), qargs=at)
        if len(qs) != 2:
            continue
        f, relax = gate_channel(backend.target, ins.operation.name, qs, gate_error, thermal_relaxation)
        if f < 1:
            total = total.compose(SuperOp(depolarizing_error(1 - f, 2)), qargs=at)
        for j, (gamma, lam) in enumerate(relax):
            if gamma or lam:
                total = total.compose(SuperOp(amplitude_damping_error(gamma).compose(phase_damping_error(lam))),
                                      qargs=[at[j]])
    paulis = [np.eye(2), np.array([[0, 1], [1, 0]]), np.array([[0, -1j], [1j, 0]]), np.diag([1.0, -1.0])]
    out = {}
    for src, dst in ((first, second), (second, first)):
        for partner, rho_p in (("zero", np.diag([1.0, 0.0])), ("mixed", np.eye(2) / 2)):
            t = np.zeros((4, 4))
            for j, pj in enumerate(paulis):
                # qiskit's order: local qubit 0 is the right tensor factor
                rho = np.kron(rho_p, pj / 2) if local[src] == 0 else np.kron(pj / 2, rho_p)
                r = (total.data @ rho.reshape(-1, order="F")).reshape(4, 4, order="F").reshape(2, 2, 2, 2)
                red = np.einsum("ijik->jk", r) if local[dst] == 0 else np.einsum("ijkj->ik", r)
                for i, pi in enumerate(paulis):
                    t[i, j] = float(np.real(np.trace(pi @ red)))
            t[0] = (1.0, 0.0, 0.0, 0.0)
            out[src, dst, partner] = t
    return out


def _fit(t: np.ndarray) -> tuple[float, float, float]:
    """(f, gamma, lambda) of depolarising(f) then AmplitudeDamping(gamma) then PhaseDamping(lambda) nearest a Pauli
    transfer matrix: gamma from its offset along Z, f from the Z shrink, lambda from the transverse shrink."""
    gamma = min(max(float(t[3, 0]), 0.0), 1 - 1e-12)
    f = float(t[3, 3]) / (1 - gamma)
    transverse = (float(t[1, 1]) + float(t[2, 2])) / 2
    lam = 1 - (transverse / (f * math.sqrt(1 - gamma))) ** 2 if f > 0 else 1.0
    return min(max(f, 0.0), 1.0), gamma, min(max(lam, 0.0), 1.0)


# ----------------------------------------------------------------------------- the fast route's effective model

@dataclass
class _Budget:
    """Channels composed in one place, in the log domain: depolarising shrink, 1 - gamma, 1 - lambda."""

    log_f: float = 0.0
    log_amp: dict = field(default_factory=dict)  # wire -> sum log(1 - gamma)
    log_phase: dict = field(default_factory=dict)

    def depolarize(self, f: float, weight: float = 1.0):
        self.log_f += weight * math.log(max(f, 1e-300))

    def relax(self, wire, gamma: float, lam: float, weight: float = 1.0):
        self.log_amp[wire] = self.log_amp.get(wire, 0.0) + weight * math.log1p(-min(gamma, 1 - 1e-16))
        self.log_phase[wire] = self.log_phase.get(wire, 0.0) + weight * math.log1p(-min(lam, 1 - 1e-16))

    def take(self, other: "_Budget"):
        self.log_f += other.log_f
        for w, v in other.log_amp.items():
            self.log_amp[w] = self.log_amp.get(w, 0.0) + v
        for w, v in other.log_phase.items():
            self.log_phase[w] = self.log_phase.get(w, 0.0) + v

    def damping(self, wire, share: float = 1.0) -> tuple[float, float]:
        return (-math.expm1(share * self.log_amp.get(wire, 0.0)), -math.expm1(share * self.log_phase.get(wire, 0.0)))


_CZ_EQUIVALENT = {"swap": 3.0, "cx": 1.0, "cz": 1.0, "ecr": 1.0}  # native 2-qubit gates per routed 2-qubit op (else 2)


def effective_model(t: Transpiled, readout: bool = True, gate_error: bool = True, thermal_relaxation: bool = True):
    """The fast route's :class:`~vkd_policy.noise.LocalNoiseModel` for a transpiled head (module docstring).

    1. The routed circuit is walked in order, tracking which logical wire each physical qubit holds (SWAPs
       move them). Each CNOT of the rings is matched to its layer and position and carries its coupler's
       native gate channel (a 2-qubit depolarising channel commutes with any gate on its pair, so that part
       is exact) and relaxation, in the frame the native gate leaves them in (:func:`cnot_frame`: exact too).
       A SWAP gives each wire it moves its exact channel on the state it carries (:func:`swap_transfer`, a
       Pauli transfer matrix), after the wire's previous ring CNOT (``between``), or, before its first one,
       fitted to depolarising + damping after the embedding; what it leaves correlated with its partner is
       lost.
    2. The native 2-qubit gates are counted per coupler in the transpiled circuit, so the totals are the
       compiled circuit's (optimisation may merge a SWAP with a CNOT); each routed op on the coupler gets its
       share.
    3. The native 1-qubit gates (sx, x; rz is virtual and free) on each physical qubit are shared among the
       logical wires that qubit held, in proportion to the 2-qubit ops it took part in with each, and spread
       evenly over each wire's 1-qubit gates in the logical circuit.
    4. Amplitude head: everything before the ``vkd:embedding`` barrier (the compiled state preparation) goes
       to the wire's channel after the embedding: a 2-qubit gate's depolarising shrinks each wire it touches
       (its effect on a one-wire marginal), relaxation per wire.
    5. Readout: each wire's (p01, p10) is that of the physical qubit it is measured on.

    Depolarising channels compose by multiplying their shrink factors, amplitude and phase damping by
    multiplying 1 - gamma and 1 - lambda; aer's per-gate channels (:func:`gate_channel`) are exact, what is
    approximate is where they sit (damping and 1-qubit depolarising moved past gates they do not commute
    with; correlations a SWAP's error leaves between two wires). ``readout``, ``gate_error`` and
    ``thermal_relaxation`` switch parts off, as ``NoiseModel.from_backend``'s flags do."""
    from vkd_policy import noise as vnoise

    backend = load_backend(t.device)
    target = backend.target
    n = _qubits(t.kind)
    prep_routed = _before_barrier(t.routed) if t.kind == "amplitude" else set()
    prep_final = _before_barrier(t.circuit) if t.kind == "amplitude" else set()

    def channel(name, qs):
        return gate_channel(target, name, qs, gate_error=gate_error, thermal_relaxation=thermal_relaxation)

    def index(circuit, ins):
        return tuple(circuit.find_bit(q).index for q in ins.qubits)

    # native gates of the transpiled circuit: 2-qubit counts per (segment, coupler), 1-qubit budgets per (segment, qubit)
    native_2q: dict = {}
    native_name: dict = {}
    one_q: dict = {}
    for i, ins in enumerate(t.circuit.data):
        name = ins.operation.name
        if name in ("barrier", "measure", "delay"):
            continue
        seg = "prep" if i in prep_final else "block"
        qs = index(t.circuit, ins)
        if len(qs) == 2:
            c = tuple(sorted(qs))
            native_2q[seg, c] = native_2q.get((seg, c), 0) + 1
            native_name[c] = (name, qs)
        elif len(qs) == 1:
            f, relax = channel(name, qs)
            b = one_q.setdefault((seg, qs[0]), _Budget())
            b.depolarize(f)
            b.relax(qs[0], *relax[0])
        else:
            raise AssertionError(f"a {len(qs)}-qubit gate {name} in the transpiled circuit")

    # the routed circuit: which logical wire sits where, each 2-qubit op's coupler
    host = {p: q for q, p in enumerate(t.initial)}
    events = []  # (segment, op name, physical qubits, logical wires on them before the op)
    for i, ins in enumerate(t.routed.data):
        qs = index(t.routed, ins)
        name = ins.operation.name
        if len(qs) != 2 or name in ("barrier", "measure"):
            continue
        seg = "prep" if i in prep_routed else "block"
        events.append((seg, name, qs, (host.get(qs[0]), host.get(qs[1]))))
        if name == "swap":
            a, b = host.pop(qs[0], None), host.pop(qs[1], None)
            if b is not None:
                host[qs[0]] = b
            if a is not None:
                host[qs[1]] = a
    routed_2q: dict = {}
    for seg, name, qs, _ in events:
        c = tuple(sorted(qs))
        routed_2q[seg, c] = routed_2q.get((seg, c), 0.0) + _CZ_EQUIVALENT.get(name, 2.0)

    def native_cost(seg, qs, name):
        """The native 2-qubit gates this routed op stands for, and their channel (f, relax per physical qubit)."""
        c = tuple(sorted(qs))
        total = native_2q.get((seg, c), 0)
        if not total:
            return 0.0, 1.0, {}
        count = total * _CZ_EQUIVALENT.get(name, 2.0) / routed_2q[seg, c]
        gate, physical = native_name[c]
        f, relax = channel(gate, physical)
        return count, f, dict(zip(physical, relax))

    prep = {q: _Budget() for q in range(n)}  # after the embedding
    cnot = {(l, k): _Budget() for l in range(2) for k in range(n)}  # ring CNOT (layer, position): its 2-qubit part
    after = {(l, k, q): _Budget() for l in range(2) for k in range(n) for q in (k, (k + 1) % n)}  # and per wire
    between = {key: np.eye(4) for key in after}  # what the wires meet after that CNOT: their SWAPs' transfer matrices
    where = {q: None for q in range(n)}  # the between-slot a wire's next SWAP goes to (None: still before its first CNOT)
    current = dict(prep)  # where a wire's next channels go: its timeline so far
    frames = [[None] * n for _ in range(2)]
    seen = {k: 0 for k in range(n)}
    visits: dict = {}  # (segment, physical) -> {wire: 2-qubit ops}
    for seg, name, qs, hosts in events:
        count, f, relax = native_cost(seg, qs, name)
        for j, p in enumerate(qs):  # who held p for this op (a SWAP onto an unused qubit: the wire arriving)
            h = hosts[j] if hosts[j] is not None else (hosts[1 - j] if name == "swap" else None)
            if h is not None:
                d = visits.setdefault((seg, p), {})
                d[h] = d.get(h, 0) + 1
        if name == "swap" and seg == "block":
            # each wire the SWAP moves gets the SWAP's exact channel on the state it carries (swap_transfer)
            channels = swap_transfer(t.device, qs[0], qs[1], gate_error, thermal_relaxation)
            for j, h in enumerate(hosts):
                if h is None:
                    continue
                tm = channels[qs[j], qs[1 - j], "zero" if hosts[1 - j] is None else "mixed"]
                if where[h] is None:
                    fh, gamma, lam = _fit(tm)
                    prep[h].depolarize(fh)
                    prep[h].relax(h, gamma, lam)
                else:
                    between[where[h]] = tm @ between[where[h]]
            continue
        if name == "swap":  # in the amplitude head's state preparation: the pair's mean relaxation on each wire
            mean = [sum(r[i] for r in relax.values()) / max(len(relax), 1) for i in (0, 1)]
            for h in hosts:
                if h is not None:
                    current[h].depolarize(f, count)
                    current[h].relax(h, *mean, weight=count)
            continue
        if seg == "prep":
            for p, h in zip(qs, hosts):
                if h is not None:
                    current[h].depolarize(f, count)
                    current[h].relax(h, *relax.get(p, (0.0, 0.0)), weight=count)
            continue
        a, b = hosts
        if a is None or b is None or b != (a + 1) % n or name not in ("cx", "cz", "unitary"):
            raise AssertionError(f"routed op {name} on logical wires {hosts} is not a CNOT of the ring")
        layer = seen[a]
        seen[a] += 1
        if layer >= 2:
            raise AssertionError(f"more than two CNOTs ({a}, {b}) in the routed circuit")
        cnot[layer, a].depolarize(f, count)
        frames[layer][a] = cnot_frame(t.device, qs[0], qs[1])
        for p, h in zip(qs, hosts):
            after[layer, a, h].relax(h, *relax.get(p, (0.0, 0.0)), weight=count)
            current[h] = after[layer, a, h]
            where[h] = (layer, a, h)
    if any(v != 2 for v in seen.values()):
        raise AssertionError(f"the routed circuit does not hold both CNOT rings: {seen}")

    # 1-qubit gates: each physical qubit's budget shared among the wires it held
    wires_one = {q: _Budget() for q in range(n)}
    for (seg, p), bud in one_q.items():
        shares = visits.get((seg, p))
        if not shares:
            h = t.initial.index(p) if p in t.initial else (t.measured.index(p) if p in t.measured else None)
            if h is None:
                continue
            shares = {h: 1}
        total = sum(shares.values())
        for h, k in shares.items():
            dest = prep[h] if seg == "prep" else wires_one[h]
            dest.log_f += bud.log_f * k / total
            dest.relax(h, *bud.damping(p), weight=k / total)

    def one(bud, wire, share=1.0):
        return (0.75 * (1 - math.exp(share * bud.log_f)), *bud.damping(wire, share))

    m = ONE_QUBIT_GATES[t.kind]
    one_qubit = tuple(one(wires_one[q], q, 1.0 / m) for q in range(n))
    two_qubit = tuple(tuple((15 / 16 * (1 - math.exp(cnot[l, k].log_f)), *one(after[l, k, k], k),
                             *one(after[l, k, (k + 1) % n], (k + 1) % n)) for k in range(n)) for l in range(2))
    preparation = tuple(one(prep[q], q) for q in range(n))
    def tail_safe(tm, layer):  # the second ring runs on populations: drop what would feed them from coherences
        if layer == 1:
            tm = tm.copy()
            tm[3, 1] = tm[3, 2] = 0.0
        return tm

    after_rows = tuple(tuple((tail_safe(between[l, k, k], l), tail_safe(between[l, k, (k + 1) % n], l))
                             for k in range(n)) for l in range(2))
    pairs = tuple(readout_error(target, t.measured[q]) if readout else (0.0, 0.0) for q in range(n))
    return vnoise.LocalNoiseModel(one_qubit=one_qubit, two_qubit=two_qubit, readout=pairs, preparation=preparation,
                                  frames=tuple(tuple(f) for f in frames), between=after_rows)


# ----------------------------------------------------------------------------- the reference route (qiskit-aer)

@lru_cache(maxsize=None)
def aer_noise_model(device: str):
    """``qiskit_aer.noise.NoiseModel.from_backend`` of the device model: built once per process (seconds), reused."""
    try:
        from qiskit_aer.noise import NoiseModel
    except ImportError:
        raise VkdError(*_MISSING) from None
    return NoiseModel.from_backend(load_backend(device))


@lru_cache(maxsize=None)
def aer_simulator(device: str, method: str = "automatic"):
    """``AerSimulator.from_backend`` with the cached noise model (the backend's target: its gates and couplers)."""
    from qiskit_aer import AerSimulator

    return AerSimulator.from_backend(load_backend(device), noise_model=aer_noise_model(device), method=method)


def reference_route(kind: str) -> str:
    """How :func:`reference_expectations` runs ``kind``'s circuit (see there)."""
    return ("pennylane-qiskit qiskit.remote on AerSimulator.from_backend" if kind == "angle"
            else "qiskit-aer AerSimulator.from_backend (directly)")


def _pennylane_device(n: int, device: str, seed_simulator: int, seed_transpiler: int, optimization_level: int):
    import pennylane as qml

    return qml.device("qiskit.remote", wires=n, backend=aer_simulator(resolve(device)), seed_transpiler=seed_transpiler,
                      optimization_level=optimization_level, options={"simulator": {"seed_simulator": int(seed_simulator)}})


def pennylane_transpiled(kind: str, inputs, weights, device: str = DEFAULT_DEVICE, seed_transpiler: int = 0,
                         optimization_level: int = OPTIMIZATION_LEVEL):
    """The circuit pennylane-qiskit's ``qiskit.remote`` device runs for one sample: its own conversion of the
    head's PennyLane circuit (heads.circuit, with ``qml.sample()`` of all wires), compiled by the device itself."""
    import pennylane as qml
    from pennylane_qiskit.converter import circuit_to_qiskit

    n = _qubits(kind)
    dev = _pennylane_device(n, device, 0, seed_transpiler, optimization_level)
    tape = qml.tape.QuantumScript(_pennylane_operations(kind, inputs, weights, barrier=False),
                                  [qml.sample(wires=range(n))], shots=16)
    (tape,), _ = dev.preprocess_transforms()([tape])
    (compiled,) = dev.compile_circuits([circuit_to_qiskit(tape, n, diagonalize=True, measure=True)])
    return compiled


def reference_expectations(kind: str, inputs, weights, device: str = DEFAULT_DEVICE, shots: int = 4096,
                           seed: int = 0, seed_transpiler: int = 0,
                           optimization_level: int = OPTIMIZATION_LEVEL) -> np.ndarray:
    """<Z_q> [B, n] from ``shots`` shots per sample of the head's circuit, transpiled to the device model (with
    ``seed_transpiler`` and ``optimization_level``) and run on qiskit-aer with the device's noise model (built
    once, :func:`aer_noise_model`); sample i is seeded ``seed + i``. inputs [B, .] circuit inputs, weights [2, n, 2].

    The angle head runs through pennylane-qiskit's ``qiskit.remote`` device (backend ``AerSimulator.from_backend``;
    the device converts the PennyLane circuit, transpiles it, runs the Sampler primitive; its transpiled circuit
    is :func:`transpile_head`'s, instruction for instruction: tested). The amplitude head runs its
    :func:`transpile_head` circuit on the same AerSimulator directly: pennylane-qiskit 0.45.0 cannot convert a
    ``qml.Barrier`` (a TypeError in its converter), which keeps the compiled state preparation apart, and it
    turns the embedding into ``Initialize`` (resets on every qubit first), so it would run another circuit."""
    import pennylane as qml

    backend = load_backend(device)
    check_fits(backend, kind)
    n = _qubits(kind)
    x = _array(inputs)
    x = x[None] if x.ndim == 1 else x
    out = np.empty((len(x), n))
    for i, row in enumerate(x):
        if kind == "angle":
            dev = _pennylane_device(n, device, int(seed) + i, seed_transpiler, optimization_level)
            tape = qml.tape.QuantumScript(_pennylane_operations(kind, row, weights, barrier=False),
                                          [qml.sample(wires=range(n))], shots=int(shots))
            (samples,) = qml.execute([tape], dev)
            out[i] = 1.0 - 2.0 * np.asarray(samples, dtype=np.float64).mean(axis=0)
        else:
            t = transpile_head(kind, row, weights, device, seed=seed_transpiler, optimization_level=optimization_level)
            counts = aer_simulator(resolve(device)).run(t.circuit, shots=int(shots),
                                                        seed_simulator=int(seed) + i).result().get_counts()
            z = np.zeros(n)
            for bits, c in counts.items():  # clbit q is the string's q-th character from the right
                z += c * np.array([1 - 2 * int(bits[-1 - q]) for q in range(n)])
            out[i] = z / int(shots)
    return out


def exact_reference(t: Transpiled, noise_model=None, readout: bool = True) -> np.ndarray:
    """<Z_q> [n] of a transpiled head with the device's noise model (default: its full ``from_backend`` model),
    exactly: aer's density-matrix method, no shots, and the readout confusion of each measured qubit applied to
    the probabilities (aer applies the same per-qubit ReadoutError at measurement)."""
    from qiskit_aer import AerSimulator

    n = _qubits(t.kind)
    circ = t.circuit.remove_final_measurements(inplace=False)
    circ.save_probabilities(qubits=list(t.measured))
    sim = AerSimulator(method="density_matrix", noise_model=noise_model or aer_noise_model(t.device))
    probs = np.asarray(sim.run(circ).result().data()["probabilities"], dtype=np.float64)
    k = np.arange(2 ** n)
    z = np.array([probs @ (1 - 2 * ((k >> q) & 1)) for q in range(n)])  # saved qubit q is bit q
    if readout:
        target = load_backend(t.device).target
        pairs = np.array([readout_error(target, p) for p in t.measured])
        z = (1 - pairs[:, 0] - pairs[:, 1]) * z + (pairs[:, 1] - pairs[:, 0])
    return z


def aer_statevector_expectations(circuit) -> np.ndarray:
    """Noiseless <Z_q> of an (untranspiled) head circuit on aer's statevector method: the anchor that the Qiskit
    circuit is the fused simulator's."""
    from qiskit_aer import AerSimulator

    circ = circuit.remove_final_measurements(inplace=False)
    n = circ.num_qubits
    circ.save_statevector()
    sim = AerSimulator(method="statevector")
    from qiskit import transpile

    # aer runs StatePreparation once it is unrolled (optimization level 0: nothing but the unrolling)
    state = np.asarray(sim.run(transpile(circ, sim, optimization_level=0)).result().get_statevector())
    probs = np.abs(state) ** 2
    k = np.arange(2 ** n)
    return np.array([probs @ (1 - 2 * ((k >> q) & 1)) for q in range(n)])


# ----------------------------------------------------------------------------- what a QPU would cost

def _rep_delay(backend) -> float | None:
    try:
        config = backend.configuration()
    except Exception:  # noqa: BLE001 - a backend without a configuration: no repetition delay known
        return None
    value = getattr(config, "default_rep_delay", None)
    return float(value) if value is not None else None


def resources(kind: str, device: str = DEFAULT_DEVICE, shots: int = 1024, seed: int = 0,
              optimization_level: int = OPTIMIZATION_LEVEL, envs=None) -> dict:
    """The head's circuit on the device model, as hardware would run it: the transpiled circuit's depth, 2-qubit
    gates and SWAPs (the amplitude head's state preparation counted, and also shown on its own), its duration
    from the calibration (the longest path through the gate durations, measurement included), and the wall time
    per action at ``shots`` shots with the backend's repetition delay between shots, against the control rate
    (:func:`vkd_env.envs.control_rate_hz`) of each env in ``envs`` (vkd names or gymnasium ids; default the
    builtins, :data:`vkd_env.envs.BUILTINS`). A generic sample (:func:`random_inputs` with ``seed``) is transpiled
    with ``seed_transpiler=seed``."""
    if isinstance(shots, bool) or not isinstance(shots, int) or shots < 1:
        raise VkdError(f"shots must be a positive integer, got {shots!r}", "pass --shots N with N >= 1")
    from vkd_env.envs import BUILTINS, control_rate_hz

    rates = {env: control_rate_hz(env) for env in (BUILTINS if envs is None else envs)}  # an unknown env: refused first
    backend = load_backend(device)
    check_fits(backend, kind)
    x, w = random_inputs(kind, seed)
    t = transpile_head(kind, x, w, device, seed=seed, optimization_level=optimization_level)
    tc = t.circuit
    target = backend.target
    ops = dict(tc.count_ops())
    two = [ins for ins in tc.data if ins.operation.num_qubits == 2]
    active = sorted({tc.find_bit(q).index for ins in tc.data if ins.operation.name != "barrier" for q in ins.qubits})
    fidelity = 1.0
    for ins in tc.data:
        props = target[ins.operation.name].get(tuple(tc.find_bit(q).index for q in ins.qubits)) \
            if ins.operation.name in target and ins.operation.name != "barrier" else None
        if props is not None and props.error:
            fidelity *= 1 - props.error
    duration = float(tc.estimate_duration(target, unit="s"))
    rep_delay = _rep_delay(backend)
    per_shot = duration + (rep_delay or 0.0)
    per_action = shots * per_shot
    rate = 1.0 / per_action
    out = {
        "device": t.device, "device_qubits": backend.num_qubits, "head": kind, "qubits": _qubits(kind),
        "optimization_level": optimization_level, "seed": seed,
        "layout": t.initial, "measured_on": t.measured, "physical_qubits_used": len(active),
        "depth": tc.depth(), "two_qubit_gates": len(two),
        "two_qubit_depth": tc.depth(lambda ins: ins.operation.num_qubits == 2),
        "one_qubit_gates": sum(1 for ins in tc.data if ins.operation.num_qubits == 1
                               and ins.operation.name not in ("rz", "measure", "barrier", "reset", "delay")),
        "virtual_rz": ops.get("rz", 0), "swaps": t.swaps, "gate_counts": {k: v for k, v in ops.items() if k != "barrier"},
        "estimated_fidelity": fidelity,
        "duration_s": duration, "rep_delay_s": rep_delay, "shots": shots,
        "per_shot_s": per_shot, "per_action_s": per_action, "actions_per_s": rate,
        "control": {env: {"hz": hz, "sustained": rate >= hz, "max_shots": int((1.0 / hz) // per_shot)}
                    for env, hz in rates.items()},
    }
    if kind == "amplitude":
        before = _before_barrier(tc)
        prep2 = sum(1 for i, ins in enumerate(tc.data) if i in before and ins.operation.num_qubits == 2)
        sub = tc.copy_empty_like()
        for i, ins in enumerate(tc.data):
            if i in before:
                sub.append(ins)
        out["preparation"] = {"two_qubit_gates": prep2, "swaps": t.swaps_preparation, "depth": sub.depth(),
                              "duration_s": float(sub.estimate_duration(target, unit="s"))}
    return out
