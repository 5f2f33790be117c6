"""Device models (``vkd_policy.device``): the VQC heads on IBM fake backends, offline.

* The anchor: the Qiskit circuit of a head (``device.head_circuit``) is the fused simulator's circuit (noiseless
  <Z> on aer's statevector, 1e-6; measured ~1e-16), and so is its transpiled form on FakeTorino (layout and
  measured qubits read back right); pennylane-qiskit's ``qiskit.remote`` device compiles the angle head's
  PennyLane circuit into the same transpiled circuit, instruction for instruction.
* The fast route's simulator: a ``LocalNoiseModel`` (per-wire, per-CNOT strengths) is NoiseModel's rule wire by
  wire (a uniform one gives NoiseModel's numbers), and equals aer's density matrix of the logical circuit with
  the same channels inserted (1e-10), both heads; each physical gate's channel is aer's ``from_backend`` one.
* The approximation: the fast route's <Z> against aer's density matrix of the transpiled circuit with the full
  FakeTorino noise model (exact, no shots): measured 0.0035 where the noise itself moves <Z> by 0.128; bounded at
  0.006; a model that ignores the readout, reads a wire out on the wrong qubit, or leaves out what the SWAPs do
  to the wires they move, misses the bound.
* The reference's shots (pennylane-qiskit) agree with that exact value within the shot noise.
* Bad input: an unknown device model lists the names; too few qubits says so; ``vkd resources`` for both heads.
"""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from vkd_env.errors import VkdError
from vkd_policy import noise as vn

dv = pytest.importorskip("vkd_policy.device")
pytest.importorskip("qiskit_aer")
pytest.importorskip("qiskit_ibm_runtime")

QUBITS = {"angle": 8, "amplitude": 9}
DEVICE = "FakeTorino"
# the fast route against the full calibration, angle head, the sample of `calibrated` below: measured 0.0035
# (2026-12-18; deterministic: exact density matrices, seeded transpiler) where the noise itself moves <Z> by
# 0.128; the bound leaves a 1.7x margin, and every planted wrong model below misses it (0.0106 to 0.050)
FAST_VS_CALIBRATION = 0.006


def sample(kind: str, seed: int, small: bool = False):
    """(inputs, weights) as numpy; ``small``: weights near 0, so <Z> stays large and noise shows."""
    if not small:
        return dv.random_inputs(kind, seed)
    rng = np.random.default_rng(seed)
    n = QUBITS[kind]
    x = rng.uniform(-0.8, 0.8, n) if kind == "angle" else dv.random_inputs(kind, seed)[0]
    return x, rng.uniform(-0.6, 0.6, (2, n, 2))


def fused_z(kind, x, w, noise=None):
    return vn.expectations(kind, torch.as_tensor(x)[None], torch.as_tensor(w), noise=noise)[0].numpy()


# ----------------------------------------------------------------------------- the circuit anchor

@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_the_qiskit_circuit_is_the_fused_circuit_on_aers_statevector(kind):
    for seed in (0, 1):
        x, w = dv.random_inputs(kind, seed)
        z = dv.aer_statevector_expectations(dv.head_circuit(kind, x, w))
        assert np.abs(z - fused_z(kind, x, w)).max() < 1e-6
    # an all-zero feature vector enters as the uniform superposition (VQCHead.circuit_inputs), here too
    if kind == "amplitude":
        from vkd_policy.heads import make_head

        u = make_head("amplitude", 2).circuit_inputs(torch.zeros(1, 512, dtype=torch.float64))[0].numpy()
        w = dv.random_inputs(kind, 2)[1]
        assert np.abs(dv.aer_statevector_expectations(dv.head_circuit(kind, u, w)) - fused_z(kind, u, w)).max() < 1e-6


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_the_transpiled_circuit_is_still_the_heads_circuit_with_its_layout_read_back(kind):
    from qiskit import transpile
    from qiskit_aer import AerSimulator

    x, w = dv.random_inputs(kind, 0)
    t = dv.transpile_head(kind, x, w, DEVICE, seed=0)
    # the post-routing capture changes nothing: the same circuit as plain transpile()
    plain = transpile(dv.head_circuit(kind, x, w), dv.load_backend(DEVICE), optimization_level=dv.OPTIMIZATION_LEVEL,
                      seed_transpiler=0)
    assert plain == t.circuit
    assert t.swaps > 0  # a ring of 8 or 9 does not fit heavy-hex: routing inserted SWAPs
    # noiseless, the transpiled circuit read on the measured qubits is the fused <Z> (layout, routing, mapping)
    circ = t.circuit.remove_final_measurements(inplace=False)
    circ.save_probabilities(qubits=t.measured)
    probs = np.asarray(AerSimulator(method="statevector").run(circ).result().data()["probabilities"])
    k = np.arange(2 ** QUBITS[kind])
    z = np.array([probs @ (1 - 2 * ((k >> q) & 1)) for q in range(QUBITS[kind])])
    assert np.abs(z - fused_z(kind, x, w)).max() < 1e-6


@pytest.mark.slow  # builds FakeTorino's aer noise model (~10 s; cached for the tests below)
def test_pennylane_qiskit_compiles_the_angle_head_into_the_same_transpiled_circuit():
    x, w = dv.random_inputs("angle", 3)

    def ops(c):
        return [(i.operation.name, tuple(round(float(p), 12) for p in i.operation.params),
                 tuple(c.find_bit(q).index for q in i.qubits)) for i in c.data]

    assert ops(dv.pennylane_transpiled("angle", x, w, DEVICE)) == ops(dv.transpile_head("angle", x, w, DEVICE).circuit)


# ----------------------------------------------------------------------------- the local noise model

def random_local(n: int, seed: int, prep: bool, frames: bool) -> vn.LocalNoiseModel:
    from scipy.stats import unitary_group

    rng = np.random.default_rng(seed)

    def u(*shape, top=0.05):
        return rng.uniform(0, top, shape).tolist()

    def rz(phi):
        return np.diag([np.exp(-0.5j * phi), np.exp(0.5j * phi)])

    hadamard = np.array([[1, 1], [1, -1]]) / np.sqrt(2)
    # layer 1 runs on populations alone (vkd_policy.noise): frames that keep coherences out of populations there
    # (as CZ's and ECR's do); layer 0 any unitaries
    framed = [[tuple(unitary_group.rvs(2, random_state=rng) for _ in range(2)) for _ in range(n)],
              [(rz(rng.uniform(0, 6)), hadamard @ rz(rng.uniform(0, 6))) for _ in range(n)]]

    def transfer(layer):  # a random channel's Pauli transfer matrix (layer 1: one that keeps coherences out of populations)
        from qiskit.quantum_info import PTM, Operator
        from qiskit_aer.noise import amplitude_damping_error, depolarizing_error

        frame = unitary_group.rvs(2, random_state=rng) if layer == 0 else rz(rng.uniform(0, 6))
        err = depolarizing_error(rng.uniform(0, 0.05), 1).compose(amplitude_damping_error(rng.uniform(0, 0.05)))
        # frame, then the error, then frame^dagger (qiskit's a.compose(b): a first)
        return np.real(PTM(Operator(frame)).compose(PTM(err)).compose(PTM(Operator(frame.conj().T))).data)

    return vn.LocalNoiseModel(one_qubit=u(n, 3), two_qubit=[u(n, 7, top=0.08) for _ in range(2)],
                              readout=u(n, 2, top=0.06), preparation=u(n, 3) if prep else (),
                              frames=framed if frames else (),
                              between=[[(transfer(l), transfer(l)) for _ in range(n)] for l in range(2)] if frames else ())


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_a_uniform_local_model_is_the_noise_model(kind):
    n = QUBITS[kind]
    x, w = dv.random_inputs(kind, 4)
    model = vn.NoiseModel(1e-2, 3e-2, 2e-3, 4e-3, (0.02, 0.05))
    assert np.abs(fused_z(kind, x, w, model) - fused_z(kind, x, w, model.local(n))).max() < 1e-12


def test_a_local_model_refuses_bad_rows_naming_them():
    good = random_local(8, 0, True, False)
    with pytest.raises(ValueError, match=r"one_qubit\[2\]\[1\]"):
        vn.LocalNoiseModel(one_qubit=[[0, 0, 0]] * 2 + [[0, 1.5, 0]] + [[0, 0, 0]] * 5, two_qubit=good.two_qubit,
                           readout=good.readout)
    with pytest.raises(ValueError, match="two_qubit"):
        vn.LocalNoiseModel(one_qubit=good.one_qubit, two_qubit=good.two_qubit[:1], readout=good.readout)
    with pytest.raises(ValueError, match="readout"):
        vn.LocalNoiseModel(one_qubit=good.one_qubit, two_qubit=good.two_qubit, readout=good.readout[:7])
    with pytest.raises(ValueError, match="wires"):
        fused_z("amplitude", *dv.random_inputs("amplitude", 0), good)  # 8 wires for a 9-qubit circuit


def aer_logical_expectations(kind, x, w, model: vn.LocalNoiseModel) -> np.ndarray:
    """<Z> of the logical (untranspiled) circuit on aer's density matrix with the model's channels inserted as
    aer QuantumErrors by the rule (an independent implementation of LocalNoiseModel)."""
    from qiskit import QuantumCircuit, transpile
    from qiskit.circuit.library import StatePreparation
    from qiskit_aer import AerSimulator
    from qiskit_aer.noise import amplitude_damping_error, depolarizing_error, phase_damping_error

    n = QUBITS[kind]
    qc = QuantumCircuit(n)

    def one(q, p1, gamma, lam):
        for err in ((depolarizing_error(4 * p1 / 3, 1) if p1 else None), (amplitude_damping_error(gamma) if gamma else None),
                    (phase_damping_error(lam) if lam else None)):
            if err is not None:
                qc.append(err.to_instruction(), [q])

    def gate(op, q, *args):
        getattr(qc, op)(*args, q)
        one(q, *model.one_qubit[q])

    if kind == "angle":
        for q in range(n):
            gate("ry", q, float(x[q]))
    else:
        qc.append(StatePreparation(x / np.linalg.norm(x)), list(reversed(range(n))))
    if model.preparation:
        for q in range(n):
            one(q, *model.preparation[q])
    for layer in range(2):
        for q in range(n):
            gate("ry", q, float(w[layer, q, 0]))
            gate("rz", q, float(w[layer, q, 1]))
        for q in range(n):
            a, b = q, (q + 1) % n
            p2, p1a, ga, la, p1b, gb, lb = model.two_qubit[layer][q]
            qc.cx(a, b)
            if p2:
                qc.append(depolarizing_error(16 * p2 / 15, 2).to_instruction(), [a, b])
            for wire, strengths, frame in ((a, (p1a, ga, la), 0), (b, (p1b, gb, lb), 1)):
                u = np.array(model.frames[layer][q][frame]) if model.frames else None
                if u is not None:  # the channel in the frame u: u N(u^dagger rho u) u^dagger
                    qc.unitary(u.conj().T, [wire])
                one(wire, *strengths)
                if u is not None:
                    qc.unitary(u, [wire])
                if model.between:  # then the between channel, given by its Pauli transfer matrix
                    from qiskit.quantum_info import PTM, Kraus

                    qc.append(Kraus(PTM(np.array(model.between[layer][q][frame]))), [wire])
    qc.save_probabilities()
    sim = AerSimulator(method="density_matrix")
    probs = np.asarray(sim.run(transpile(qc, sim, optimization_level=0)).result().data()["probabilities"])
    k = np.arange(2 ** n)
    z = np.array([probs @ (1 - 2 * ((k >> q) & 1)) for q in range(n)])
    pairs = np.array(model.readout)
    return (1 - pairs[:, 0] - pairs[:, 1]) * z + (pairs[:, 1] - pairs[:, 0])


@pytest.mark.parametrize("kind", ["angle", pytest.param("amplitude", marks=pytest.mark.slow)])
def test_a_local_model_is_aers_density_matrix_with_the_same_channels(kind):
    n = QUBITS[kind]
    for seed, (prep, frames) in enumerate(((False, False), (True, True))):
        x, w = dv.random_inputs(kind, 10 + seed)
        model = random_local(n, seed, prep, frames)
        ours, theirs = fused_z(kind, x, w, model), aer_logical_expectations(kind, x, w, model)
        assert np.abs(ours - theirs).max() < 1e-10, (prep, frames)
        # that was the inference shortcut (no gradients); the per-frame density matrix gives aer's numbers too
        t, wt = torch.as_tensor(x)[None], torch.as_tensor(w)
        p = vn.readout_populations(vn.noisy_populations(kind, t, wt, model), model)
        assert np.abs((p @ vn.fused.z_signs(n).to(p.dtype))[0].numpy() - theirs).max() < 1e-10, (prep, frames)
        assert np.abs(ours - fused_z(kind, x, w)).max() > 1e-2  # the noise is there


# ----------------------------------------------------------------------------- the calibration

@pytest.mark.slow
def test_each_physical_gates_channel_is_aers_from_backend_error():
    from qiskit.quantum_info import SuperOp
    from qiskit_aer.noise import amplitude_damping_error, depolarizing_error, phase_damping_error

    noise_model = dv.aer_noise_model(DEVICE)
    target = dv.load_backend(DEVICE).target
    for name, qubits in (("sx", (0,)), ("x", (52,)), ("cz", (0, 1)), ("cz", (36, 48))):
        f, relax = dv.gate_channel(target, name, qubits)
        ours = depolarizing_error(1 - f, len(qubits))
        relax_error = None
        for gamma, lam in relax:
            e = amplitude_damping_error(gamma).compose(phase_damping_error(lam))
            relax_error = e if relax_error is None else relax_error.expand(e)
        ours = ours.compose(relax_error)
        theirs = noise_model._local_quantum_errors[name][tuple(qubits)]
        assert np.abs(SuperOp(ours).data - SuperOp(theirs).data).max() < 1e-12, (name, qubits)
    assert dv.readout_error(target, 0) == (target["measure"][(0,)].error,) * 2


@pytest.fixture(scope="module")
def calibrated():
    """The angle head on FakeTorino, a sample with large <Z>: (x, w, transpiled, exact reference <Z>)."""
    x, w = sample("angle", 5, small=True)
    t = dv.transpile_head("angle", x, w, DEVICE, seed=0)
    return x, w, t, dv.exact_reference(t)


@pytest.mark.slow
def test_the_fast_route_is_close_to_aer_with_the_full_calibration_and_wrong_models_are_not(calibrated):
    x, w, t, exact = calibrated
    model = dv.effective_model(t)
    error = np.abs(fused_z("angle", x, w, model) - exact).max()
    assert np.abs(fused_z("angle", x, w) - exact).max() > 5 * FAST_VS_CALIBRATION  # the noise matters here
    assert error < FAST_VS_CALIBRATION, error
    # a model derived from another input's transpile (the layout does not depend on the inputs) is as good
    x2, _ = sample("angle", 6, small=True)
    assert np.abs(fused_z("angle", x, w, dv.effective_model(dv.transpile_head("angle", x2, w, DEVICE))) - exact).max() \
        < FAST_VS_CALIBRATION
    # wrong models miss the bound: readout ignored; each wire read out on another qubit (the next wire's, or the
    # qubit it started on before routing moved it); the SWAPs' channels on the wires they move left out; no gate noise
    target = dv.load_backend(DEVICE).target
    wrong = {"no readout": dv.effective_model(t, readout=False),
             "shifted readout": _with_readout(model, [dv.readout_error(target, p) for p in t.measured[1:] + t.measured[:1]]),
             "readout before routing": _with_readout(model, [dv.readout_error(target, p) for p in t.initial]),
             "SWAPs on the moving wires left out": replace(model, between=()),
             "no gate noise": vn.LocalNoiseModel(one_qubit=[[0, 0, 0]] * 8, two_qubit=[[[0] * 7] * 8] * 2,
                                                 readout=model.readout)}
    for what, m in wrong.items():
        assert np.abs(fused_z("angle", x, w, m) - exact).max() > FAST_VS_CALIBRATION, what
    # the native gate's frame matters less on a CZ device (only the target's relaxation moves), but it helps
    assert np.abs(fused_z("angle", x, w, replace(model, frames=())) - exact).max() > error


def _with_readout(model, pairs):
    return replace(model, readout=tuple(pairs))


@pytest.mark.slow
def test_the_reference_route_with_shots_agrees_with_the_exact_value(calibrated):
    x, w, t, exact = calibrated
    shots = 1024
    z = dv.reference_expectations("angle", x, w, DEVICE, shots=shots, seed=3, seed_transpiler=0)[0]
    sigma = np.sqrt((1 - exact ** 2) / shots)
    assert (np.abs(z - exact) / sigma).max() < 5
    # the same shots read with the bits inverted (a wrong clbit convention) would not pass
    assert (np.abs(-z - exact) / sigma).max() > 5


# ----------------------------------------------------------------------------- names, bad input, the CLI

def test_names_resolve_and_an_unknown_device_model_lists_the_names():
    assert {"FakeTorino", "FakeManilaV2", "FakeFez"} <= set(dv.device_names())
    assert dv.resolve("torino") == dv.resolve("fake_torino") == dv.resolve("FakeTorino") == "FakeTorino"
    assert dv.resolve("manila") == "FakeManilaV2"
    with pytest.raises(VkdError) as error:
        dv.resolve("FakeNowhere")
    assert "'FakeNowhere'" in error.value.problem and "FakeTorino" in error.value.fix and "FakeManilaV2" in error.value.fix


def test_a_device_model_with_too_few_qubits_says_so():
    with pytest.raises(VkdError, match="FakeManilaV2 has 5 qubits; the angle head's circuit needs 8"):
        dv.transpile_head("angle", *dv.random_inputs("angle", 0), "FakeManilaV2")
    with pytest.raises(VkdError, match="needs 9"):
        dv.resources("amplitude", "FakeManilaV2")


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_vkd_resources_reports_depth_gates_swaps_duration_and_rate(kind, capsys):
    from vkd_train.cli.main import main

    assert main(["resources", "--head", kind, "--device-model", DEVICE, "--shots", "1024", "--seed", "0", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["device"] == DEVICE and r["head"] == kind and r["qubits"] == QUBITS[kind]
    assert r["depth"] > 0 and r["two_qubit_gates"] > 0 and r["swaps"] > 0 and r["duration_s"] > 0
    assert r["rep_delay_s"] == pytest.approx(250e-6)
    assert r["per_action_s"] == pytest.approx(1024 * (r["duration_s"] + r["rep_delay_s"]))
    assert r["actions_per_s"] == pytest.approx(1 / r["per_action_s"])
    assert set(r["control"]) == {"cartpole", "acrobot"}
    for env, c in r["control"].items():
        assert c["sustained"] == (r["actions_per_s"] >= c["hz"])
        assert c["max_shots"] == int((1 / c["hz"]) // r["per_shot_s"])
    if kind == "amplitude":  # the 512-amplitude state preparation is most of the circuit
        assert r["preparation"]["two_qubit_gates"] > 0.8 * r["two_qubit_gates"] > 500
    else:
        assert r["two_qubit_gates"] == 16 + 3 * r["swaps"]  # 16 CNOTs and the SWAPs, one CZ each / three each
    assert main(["resources", "--head", kind]) == 0
    out = capsys.readouterr().out
    assert "SWAPs inserted by routing" in out and "cartpole at 50 Hz" in out and "acrobot at 5 Hz" in out


def test_vkd_resources_bad_input_is_a_message_not_a_traceback(capsys):
    from vkd_train.cli.main import main

    assert main(["resources", "--head", "angle", "--device-model", "FakeNowhere"]) == 2
    err = capsys.readouterr().err
    assert "unknown device model 'FakeNowhere'" in err and "FakeTorino" in err and "Traceback" not in err
    assert main(["resources", "--head", "angle", "--device-model", "FakeManilaV2"]) == 2
    err = capsys.readouterr().err
    assert "has 5 qubits" in err and "Traceback" not in err
    assert main(["bench", "noise", "--device-model", "FakeNowhere"]) == 2
    assert "unknown device model" in capsys.readouterr().err


def test_the_core_imports_without_qiskit_and_says_what_to_install():
    code = (
        "import sys\n"
        "for m in ('qiskit', 'qiskit_aer', 'qiskit_ibm_runtime', 'pennylane_qiskit'): sys.modules[m] = None\n"
        "import vkd_policy.device as d, vkd_train.bench.resources, vkd_train.bench.noise\n"
        "from vkd_env.errors import VkdError\n"
        "try:\n    d.device_names()\nexcept VkdError as e:\n    print('OK', e.fix)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "OK pip install -r requirements.txt" in out.stdout, out.stderr[-2000:]
