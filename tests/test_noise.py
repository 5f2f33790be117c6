"""Shots and noise for the VQC heads (``vkd_policy.noise``), against PennyLane and against statistics.

* Noise: the density-matrix simulation against PennyLane ``default.mixed`` running the head's circuit
  (``heads.circuit``) with PennyLane's own channels inserted by the same rule, both heads, several
  weight seeds and strengths, 1e-6 in float64; zero noise is today's fused path exactly.
* Shots: the sampled bitstrings (all qubits together) against the exact joint distribution (chi-square
  over pooled basis states), the marginals (<Z_q>) and the correlations (the covariance of Z_i Z_j across
  shots) with z-scores from the exact probabilities; the same checks pass on PennyLane's own
  ``default.qubit`` samples (shots=N) and on a two-sample comparison with them, and they fail on planted
  wrong samplers (independent per-qubit sampling: right marginals, wrong correlations; wires in reversed
  order; |psi| instead of |psi|^2). The mean over repeats converges to the exact value as 1/sqrt(N).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vkd_policy import circuit_c, fused
from vkd_policy import noise as vn
from vkd_policy.heads import circuit, make_head

QUBITS = {"angle": 8, "amplitude": 9}


def weights_for(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(2, n, 2, generator=g, dtype=torch.float64) * 2 * math.pi).to(dtype)


def inputs_for(kind: str, batch: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Circuit inputs as a head makes them: pi*tanh(z) angles, or normalised ReLU features."""
    g = torch.Generator().manual_seed(1000 + seed)
    n = QUBITS[kind]
    if kind == "angle":
        x = math.pi * torch.tanh(torch.randn(batch, n, generator=g, dtype=torch.float64))
    else:
        f = torch.relu(torch.randn(batch, 2 ** n, generator=g, dtype=torch.float64))
        x = f / f.norm(dim=1, keepdim=True)
    return x.to(dtype)


# ----------------------------------------------------------------------------- the noise model

@pytest.mark.parametrize("field", ["depolarizing_1q", "depolarizing_2q", "amplitude_damping", "phase_damping"])
@pytest.mark.parametrize("bad", [-0.01, 1.0001, float("nan"), "0.1", True, None])
def test_noise_model_rejects_a_strength_outside_0_1_naming_the_field(field, bad):
    with pytest.raises(ValueError, match=field):
        vn.NoiseModel(**{field: bad})


@pytest.mark.parametrize("bad", [(0.1,), (0.1, 0.2, 0.3), (0.1, 1.5), (-0.1, 0.1), "0.1", None])
def test_noise_model_rejects_a_bad_readout_naming_it(bad):
    with pytest.raises(ValueError, match="readout"):
        vn.NoiseModel(readout=bad)


def test_noise_model_accepts_the_ends_of_the_range_and_a_scalar_readout():
    m = vn.NoiseModel(0, 1, 0.0, 1.0, 0.25)
    assert m.readout == (0.25, 0.25) and m.depolarizing_2q == 1.0
    assert vn.NoiseModel().is_zero and not vn.NoiseModel().gate_noise
    assert not vn.NoiseModel(readout=(0, 0.1)).gate_noise and not vn.NoiseModel(readout=(0, 0.1)).is_zero


def test_parse_reads_every_key_and_round_trips_through_spec():
    m = vn.NoiseModel.parse(" depol=1e-3, depol2=0.01 ,amp=1e-4,phase=2e-4,readout=0.02/0.05")
    assert m == vn.NoiseModel(1e-3, 0.01, 1e-4, 2e-4, (0.02, 0.05))
    assert vn.NoiseModel.parse("readout=0.03").readout == (0.03, 0.03)
    assert vn.NoiseModel.parse("amplitude_damping=0.1,DEPOL1=0.2") == vn.NoiseModel(0.2, 0, 0.1)
    for model in (m, vn.NoiseModel(), vn.NoiseModel(readout=(0.1, 0.1)), vn.NoiseModel(0.5, 0.25)):
        assert vn.NoiseModel.parse(model.spec()) == model
    assert vn.NoiseModel.parse("") == vn.NoiseModel.parse("none") == vn.NoiseModel()


@pytest.mark.parametrize("spec, named", [("foo=0.1", "'foo'"), ("amp=x", "amp='x'"), ("amp=2", "amp='2'"),
                                         ("amp", "'amp' is not KEY=VALUE"), ("depol=0.1,depol1=0.2", "given twice"),
                                         ("readout=0.1/0.2/0.3", "readout='0.1/0.2/0.3'"),
                                         ("readout=0.1/1.2", "readout='0.1/1.2'"), ("phase=-1e-3", "phase='-1e-3'")])
def test_parse_errors_name_the_bad_key_or_value(spec, named):
    with pytest.raises(ValueError) as error:
        vn.NoiseModel.parse(spec)
    assert named in str(error.value)


# ----------------------------------------------------------------------------- exact paths

@pytest.mark.parametrize("kind", QUBITS)
def test_probabilities_are_pennylanes_and_give_fuseds_expectations(kind):
    n = QUBITS[kind]
    for seed in (0, 1):
        w, x = weights_for(n, seed), inputs_for(kind, 4, seed)
        p = vn.probabilities(kind, x, w)
        assert p.shape == (4, 2 ** n)
        for i in range(2):  # the joint distribution, wire 0 the most significant bit
            ref = vn.reference_probabilities(circuit(kind, n), x[i].numpy(), w.numpy())
            assert np.abs(p[i].numpy() - ref).max() < 1e-10
        z = p @ fused.z_signs(n)
        assert (z - fused.infer(kind, x, w)).abs().max() < 1e-6  # the brief's bar; in fact ~1e-15
        run = fused.angle_circuit if kind == "angle" else fused.amplitude_circuit
        assert (z - run(x, w)).abs().max() < 1e-12  # the C kernels, separate code


@pytest.mark.parametrize("kind", QUBITS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_noise_is_todays_fused_path_exactly(kind, dtype):
    n = QUBITS[kind]
    w, x = weights_for(n, 3, dtype), inputs_for(kind, 5, 3, dtype)
    for zero in (None, vn.NoiseModel(), vn.NoiseModel.parse("none")):
        with torch.no_grad():
            assert torch.equal(vn.expectations(kind, x, w, noise=zero), fused.infer(kind, x, w))
        wg = w.clone().requires_grad_(True)
        run = fused.angle_circuit if kind == "angle" else fused.amplitude_circuit
        assert torch.equal(vn.expectations(kind, x, wg, noise=zero), run(x, wg))


@pytest.mark.parametrize("kind", QUBITS)
def test_the_density_matrix_without_noise_is_the_pure_state(kind):
    n = QUBITS[kind]
    w, x = weights_for(n, 4), inputs_for(kind, 3, 4)
    diagonal = vn.noisy_populations(kind, x, w, vn.NoiseModel())  # the density-matrix code, channels all identity
    assert (diagonal - vn.probabilities(kind, x, w)).abs().max() < 1e-12


# (kind, weight seed, noise spec): every channel, several strengths; PennyLane's side takes 1-10 s each
PENNYLANE_CASES = [
    ("angle", 0, "depol=2e-3,depol2=1.5e-2,amp=3e-3,phase=4e-3,readout=0.02/0.05"),
    ("angle", 1, "depol=0.05,depol2=0.1,amp=0.08,phase=0.06,readout=0.1/0.03"),
    ("angle", 2, "amp=0.2,phase=0.1"),
    ("amplitude", 0, "depol=1e-3,depol2=1e-2,amp=1e-3,phase=2e-3,readout=0.03/0.01"),
    ("amplitude", 1, "depol=0.03,amp=0.05"),
    ("amplitude", 2, "amp=0.1,phase=0.05,readout=0.04/0.01"),
]


@pytest.mark.parametrize("kind, seed, spec", PENNYLANE_CASES)
def test_noisy_expectations_equal_default_mixed_with_the_same_channels(kind, seed, spec):
    n, model = QUBITS[kind], vn.NoiseModel.parse(spec)
    w, x = weights_for(n, seed), inputs_for(kind, 3, seed)
    ours = vn.expectations(kind, x, w, noise=model)  # a batch: the compared sample is one of several
    ref = np.array(vn.reference_expectations(circuit(kind, n), x[1].numpy(), w.numpy(), model))
    assert np.abs(ours[1].numpy() - ref).max() < 1e-6
    assert np.abs(ours[1].numpy() - vn.exact(kind, x, w)[1].numpy()).max() > 1e-4  # the noise does something
    # without gradients that was the Heisenberg-picture path; the density matrix (the path with gradients) too
    assert np.abs(density_matrix_z(kind, x, w, model)[1].numpy() - ref).max() < 1e-6


def density_matrix_z(kind, x, w, model):
    """<Z> through the per-frame density matrix, the differentiable path (not the inference shortcut)."""
    p = vn.readout_populations(vn.noisy_populations(kind, x, w, model), model)
    return p @ fused.z_signs(QUBITS[kind]).to(p.dtype)


@pytest.mark.parametrize("kind", QUBITS)
def test_the_inference_shortcut_is_the_density_matrix_per_frame_and_is_cached_per_weights(kind):
    """heisenberg_expectations (the <Z> observables pulled back once per weights and model) gives the density
    matrix's numbers for every frame of a batch, for uniform and per-wire models, with gradients off; with
    gradients on, expectations runs the density matrix; new weights are new observables, not a stale cache."""
    n = QUBITS[kind]
    w, x = weights_for(n, 21), inputs_for(kind, 5, 21)
    rng = np.random.default_rng(3)
    local = vn.LocalNoiseModel(one_qubit=rng.uniform(0, 0.05, (n, 3)).tolist(),
                               two_qubit=rng.uniform(0, 0.05, (2, n, 7)).tolist(),
                               readout=rng.uniform(0, 0.05, (n, 2)).tolist())
    for model in (vn.NoiseModel.parse("depol=0.01,depol2=0.03,amp=0.02,phase=0.01,readout=0.03/0.02"), local):
        dm = density_matrix_z(kind, x, w, model)
        fast = vn.heisenberg_expectations(kind, x, w, model)
        assert fast.shape == (5, n) and (fast - dm).abs().max() < 1e-12
        assert (vn.expectations(kind, x, w, noise=model) - dm).abs().max() < 1e-12  # inference takes the shortcut
        wg = w.clone().requires_grad_(True)
        assert vn.expectations(kind, x, wg, noise=model).grad_fn is not None  # training: the density matrix
        w2 = weights_for(n, 22)
        assert (vn.heisenberg_expectations(kind, x, w2, model) - density_matrix_z(kind, x, w2, model)).abs().max() < 1e-12
        assert (vn.heisenberg_expectations(kind, x, w2, model) - fast).abs().max() > 1e-3
    # an empty batch, and torch.inference_mode (where autograd, so the pull-back, cannot run: the density matrix)
    assert vn.expectations(kind, x[:0], w, noise=local).shape == (0, n)
    with torch.inference_mode():
        inferred = vn.expectations(kind, x, w, noise=local)
    assert (inferred - density_matrix_z(kind, x, w, local)).abs().max() < 1e-12
    assert (vn.train_expectations(kind, x, w.clone().requires_grad_(True), noise=local).detach()
            - inferred).abs().max() < 1e-12  # the channels cached under inference mode still train


@pytest.mark.parametrize("kind", QUBITS)
def test_inference_takes_the_shortcut_not_a_density_matrix_per_frame(kind, monkeypatch):
    """Without gradients, expectations must not simulate a density matrix per frame (the point of the
    shortcut): with noisy_populations made to fail, it still answers, and the answer is the shortcut's."""
    n = QUBITS[kind]
    w, x = weights_for(n, 23), inputs_for(kind, 4, 23)
    model = vn.NoiseModel.parse("depol=0.01,depol2=0.02,readout=0.02")
    want = density_matrix_z(kind, x, w, model)
    vn.heisenberg_expectations(kind, x, w, model)  # the pull-back (it runs the density-matrix code once, per weights)

    def per_frame(*args, **kwargs):
        raise AssertionError("a density matrix per frame at inference")

    monkeypatch.setattr(vn, "noisy_populations", per_frame)
    with torch.no_grad():
        got = vn.expectations(kind, x, w, noise=model)
    assert (got - want).abs().max() < 1e-12


@pytest.mark.parametrize("kind", QUBITS)
def test_float32_runs_in_complex64_close_to_float64(kind):
    n, model = QUBITS[kind], vn.NoiseModel(0.01, 0.02, 0.03, 0.04, (0.02, 0.01))
    w, x = weights_for(n, 9), inputs_for(kind, 3, 9)
    single = vn.expectations(kind, x.float(), w.float(), noise=model)
    assert single.dtype == torch.float32
    assert (single.double() - vn.expectations(kind, x, w, noise=model)).abs().max() < 1e-4


def test_readout_is_pennylanes_bit_flip_at_measurement_and_the_closed_form():
    kind, n = "angle", 8
    w, x = weights_for(n, 5), inputs_for(kind, 2, 5)
    gates = vn.NoiseModel(depolarizing_1q=0.01)
    ours = vn.expectations(kind, x, w, noise=vn.NoiseModel(depolarizing_1q=0.01, readout=(0.07, 0.07)))
    ref = vn.reference_expectations(circuit(kind, n), x[0].numpy(), w.numpy(), gates, readout_prob=0.07)
    assert np.abs(ours[0].numpy() - np.array(ref)).max() < 1e-6
    # asymmetric: (1 - p01 - p10) <Z> + (p10 - p01), against the populations route
    model = vn.NoiseModel(amplitude_damping=0.02, readout=(0.03, 0.11))
    z = vn.expectations(kind, x, w, noise=vn.NoiseModel(amplitude_damping=0.02))
    p = vn.readout_populations(vn.noisy_populations(kind, x, w, model), model)
    assert (p @ fused.z_signs(n) - ((1 - 0.14) * z + 0.08)).abs().max() < 1e-12
    assert (vn.expectations(kind, x, w, noise=model) - ((1 - 0.14) * z + 0.08)).abs().max() < 1e-12


def test_noisy_expectations_are_differentiable():
    kind, n, model = "angle", 8, vn.NoiseModel(0.02, 0.05, 0.03, 0.04, (0.02, 0.03))
    w, x = weights_for(n, 6), inputs_for(kind, 2, 6)
    wg, xg = w.clone().requires_grad_(True), x.clone().requires_grad_(True)
    probe = torch.linspace(-1, 1, n, dtype=torch.float64)
    (vn.expectations(kind, xg, wg, noise=model) @ probe).sum().backward()
    eps = 1e-6
    for where, grad, base in (((0, 2, 0), wg.grad, w), ((1, 3, 1), wg.grad, w), ((1, 5, 0), wg.grad, w),
                              ((0, 4), xg.grad, x)):
        up, down = base.clone(), base.clone()
        up[where] += eps
        down[where] -= eps
        args = (lambda b: (x, b)) if base is w else (lambda b: (b, w))
        fd = ((vn.expectations(kind, *args(up), noise=model) - vn.expectations(kind, *args(down), noise=model))
              @ probe).sum() / (2 * eps)
        assert abs(float(grad[where]) - float(fd)) < 1e-6 * max(1.0, abs(float(fd)))


def test_a_coherence_feeding_a_population_is_refused():
    """The diagonal-only tail relies on it: RY mixes coherences into populations and must be refused."""
    ry = vn._ry_superop(torch.tensor(0.3, dtype=torch.float64), torch.complex128)
    with pytest.raises(AssertionError, match="coherence"):
        vn._population_transfer(ry, 1)


# ----------------------------------------------------------------------------- shots: the statistics

def _pooled_bins(expected: np.ndarray, floor: float = 5.0) -> np.ndarray:
    """A bin label per basis state: states expecting >= floor counts alone, the rest pooled into one bin."""
    labels = np.arange(len(expected))
    small = expected < floor
    if small.any():
        labels[small] = len(expected)  # the pooled bin
    return labels


def joint_chi2(counts: np.ndarray, probs: np.ndarray, shots: int) -> float:
    """Pearson's chi-square of the counts of every input [S, K] against the exact joint distribution,
    summed over inputs, as a z-score ((X^2 - df) / sqrt(2 df)). A drawn state the exact distribution
    never produces is infinitely wrong."""
    total, df = 0.0, 0
    for c, p in zip(counts, probs):
        e = shots * p
        labels = _pooled_bins(e)
        ce = np.bincount(labels, weights=c, minlength=len(e) + 1)
        ee = np.bincount(labels, weights=e, minlength=len(e) + 1)
        used = ee > 0
        if (ce[~used] > 0).any():
            return math.inf
        total += float(((ce[used] - ee[used]) ** 2 / ee[used]).sum())
        df += int(used.sum()) - 1
    return (total - df) / math.sqrt(2 * df)


def two_sample_chi2(counts_a: np.ndarray, counts_b: np.ndarray, probs: np.ndarray, shots: int) -> float:
    """Two equal-size samples from the same distribution? sum (a - b)^2 / (a + b) over the pooled bins,
    as a z-score."""
    total, df = 0.0, 0
    for a, b, p in zip(counts_a, counts_b, probs):
        labels = _pooled_bins(shots * p)
        ab = np.bincount(labels, weights=a, minlength=len(p) + 1)
        bb = np.bincount(labels, weights=b, minlength=len(p) + 1)
        used = (ab + bb) > 0
        total += float(((ab[used] - bb[used]) ** 2 / (ab[used] + bb[used])).sum())
        df += int(used.sum()) - 1
    return (total - df) / math.sqrt(2 * df)


def _signs(n: int) -> np.ndarray:
    return fused.z_signs(n).numpy()


def marginal_z(bits: np.ndarray, probs: np.ndarray) -> float:
    """Largest |z| of the <Z_q> estimates (mean of (-1)^bit over the shots) against the exact values."""
    n, shots = bits.shape[2], bits.shape[1]
    z = probs @ _signs(n)  # [S, n]
    est = (1 - 2 * bits.astype(np.float64)).mean(axis=1)
    se = np.sqrt(np.maximum(1 - z ** 2, 1e-12) / shots)
    return float(np.abs((est - z) / se).max())


def covariance_z(bits: np.ndarray, probs: np.ndarray) -> float:
    """Largest |z| of the shot covariance cov(Z_i, Z_j), i < j, against the exact <Z_i Z_j> - <Z_i><Z_j>;
    the standard error from the exact distribution (delta method: Var[(Z_i - m_i)(Z_j - m_j)] / N)."""
    n, shots = bits.shape[2], bits.shape[1]
    s = _signs(n)
    worst = 0.0
    iu = np.triu_indices(n, 1)
    for b, p in zip(bits, probs):
        zs = 1 - 2 * b.astype(np.float64)  # [N, n]
        emp = (zs.T @ zs) / shots - np.outer(zs.mean(0), zs.mean(0))
        m = p @ s
        d = s - m  # [K, n]
        exact = (d * p[:, None]).T @ d
        fourth = ((d ** 2) * p[:, None]).T @ (d ** 2)
        se = np.sqrt(np.maximum(fourth - exact ** 2, 1e-12) / shots)
        worst = max(worst, float(np.abs((emp - exact) / se)[iu].max()))
    return worst


def counts_from_bits(bits: np.ndarray) -> np.ndarray:
    n = bits.shape[2]
    index = bits.astype(np.int64) @ (1 << np.arange(n - 1, -1, -1))
    return np.stack([np.bincount(i, minlength=2 ** n) for i in index])


JOINT, MARGINAL, COVARIANCE = 5.0, 5.0, 5.5  # pass bars (z-scores; many tests each: ~1e-6 false alarms)


def verdict(bits: np.ndarray, probs: np.ndarray) -> dict:
    shots = bits.shape[1]
    return {"joint": joint_chi2(counts_from_bits(bits), probs, shots) < JOINT,
            "marginal": marginal_z(bits, probs) < MARGINAL,
            "covariance": covariance_z(bits, probs) < COVARIANCE}


# the planted defects: samplers the checks must catch

def independent_sampler(probs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
    """Each qubit on its own from its exact marginal: right <Z_q>, no correlations."""
    n = probs.shape[1].bit_length() - 1
    p1 = (1 - probs @ _signs(n)) / 2  # P(bit_q = 1)
    return (rng.random((probs.shape[0], shots, n)) < p1[:, None, :]).astype(np.uint8)


def reversed_sampler(probs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
    """Right joint draws, wires read in the opposite order (wire 0 as the least significant bit)."""
    n = probs.shape[1].bit_length() - 1
    index = np.stack([rng.choice(len(p), size=shots, p=p) for p in probs])
    return ((index[..., None] >> np.arange(n)) & 1).astype(np.uint8)


def unsquared_sampler(probs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
    """Draws from |psi| (normalised) instead of |psi|^2."""
    q = np.sqrt(probs)
    q /= q.sum(axis=1, keepdims=True)
    n = probs.shape[1].bit_length() - 1
    index = np.stack([rng.choice(len(p), size=shots, p=p) for p in q])
    return ((index[..., None] >> np.arange(n - 1, -1, -1)) & 1).astype(np.uint8)


SHOTS, INPUTS = 4096, 10


@pytest.fixture(scope="module", params=list(QUBITS))
def shot_case(request):
    """Per head: exact probabilities (PennyLane's), vkd's samples and PennyLane default.qubit's samples."""
    kind = request.param
    n = QUBITS[kind]
    w, x = weights_for(n, 7), inputs_for(kind, INPUTS, 7)
    qfunc = circuit(kind, n)
    probs = np.stack([vn.reference_probabilities(qfunc, xi.numpy(), w.numpy()) for xi in x])
    ours = vn.sample(kind, x, w, SHOTS, seed=11).numpy()
    theirs = np.stack([np.asarray(vn.reference_samples(qfunc, xi.numpy(), w.numpy(), SHOTS, seed=100 + i))
                       for i, xi in enumerate(x)]).astype(np.uint8)
    return kind, probs, ours, theirs


def test_vkd_and_pennylane_samples_pass_every_check_and_agree_with_each_other(shot_case):
    kind, probs, ours, theirs = shot_case
    assert ours.shape == theirs.shape == (INPUTS, SHOTS, QUBITS[kind]) and ours.dtype == np.uint8
    assert verdict(theirs, probs) == {"joint": True, "marginal": True, "covariance": True}  # the checks' calibration
    assert verdict(ours, probs) == {"joint": True, "marginal": True, "covariance": True}
    assert two_sample_chi2(counts_from_bits(ours), counts_from_bits(theirs), probs, SHOTS) < JOINT


def test_the_checks_catch_each_planted_wrong_sampler(shot_case):
    kind, probs, _, theirs = shot_case
    rng = np.random.default_rng(5)
    independent = independent_sampler(probs, SHOTS, rng)
    # right marginals, so only the joint distribution and the correlations can tell
    assert verdict(independent, probs) == {"joint": False, "marginal": True, "covariance": False}
    assert two_sample_chi2(counts_from_bits(independent), counts_from_bits(theirs), probs, SHOTS) > JOINT
    reverse = verdict(reversed_sampler(probs, SHOTS, rng), probs)
    assert not reverse["joint"] and not reverse["marginal"]
    unsquared = verdict(unsquared_sampler(probs, SHOTS, rng), probs)
    assert not unsquared["joint"] and not unsquared["marginal"]


@pytest.mark.parametrize("kind", QUBITS)
def test_shot_estimates_converge_to_the_exact_values_as_one_over_sqrt_n(kind):
    n, repeats = QUBITS[kind], 100
    w, x = weights_for(n, 8), inputs_for(kind, 3, 8)
    exact = fused.infer(kind, x, w)  # [3, n]
    batch = x.repeat(repeats, 1)  # repeats of the same inputs, independent shot sets
    theory = float(torch.sqrt((1 - exact ** 2).mean()))  # the rms error of one estimate times sqrt(N)
    g = torch.Generator().manual_seed(9)
    rms = {}
    for shots in (64, 256, 1024, 4096):
        est = vn.expectations(kind, batch, w, shots=shots, generator=g).reshape(repeats, 3, n)
        err = est - exact
        rms[shots] = float(err.pow(2).mean().sqrt())
        assert 0.85 < rms[shots] * math.sqrt(shots) / theory < 1.15, (shots, rms[shots], theory)
        se = torch.sqrt((1 - exact ** 2).clamp_min(1e-12) / (shots * repeats))
        assert float(((est.mean(0) - exact) / se).abs().max()) < 5  # unbiased: the mean goes to the exact value
    assert 6.5 < rms[64] / rms[4096] < 9.5  # sqrt(64) = 8


def test_shots_are_seeded_and_checked():
    kind, n = "amplitude", 9
    w, x = weights_for(n, 2), inputs_for(kind, 4, 2)
    a = vn.expectations(kind, x, w, shots=100, seed=7)
    assert torch.equal(a, vn.expectations(kind, x, w, shots=100, seed=7))
    assert not torch.equal(a, vn.expectations(kind, x, w, shots=100, seed=8))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    first = vn.expectations(kind, x, w, shots=100, generator=g1)
    assert torch.equal(first, vn.expectations(kind, x, w, shots=100, generator=g2))
    assert not torch.equal(first, vn.expectations(kind, x, w, shots=100, generator=g1))  # the generator moved on
    assert (a * 50 - torch.round(a * 50)).abs().max() < 1e-9  # means of 100 values +-1
    for bad in (0, -3, 1.5, True, "10"):
        with pytest.raises(ValueError, match="shots"):
            vn.expectations(kind, x, w, shots=bad)
    with pytest.raises(ValueError, match="generator or a seed"):
        vn.expectations(kind, x, w, shots=10, seed=1, generator=g1)
    assert vn.expectations(kind, x[:0], w, shots=10, seed=1).shape == (0, n)
    assert vn.expectations(kind, x[:0], w, noise=vn.NoiseModel(0.1)).shape == (0, n)


def test_shots_with_noise_sample_the_noisy_diagonal_through_the_readout():
    kind, n, shots = "angle", 8, 4096
    model = vn.NoiseModel(0.01, 0.03, 0.02, 0.02, (0.05, 0.12))
    w, x = weights_for(n, 10), inputs_for(kind, 6, 10)
    measured = vn.measured_populations(kind, x, w, model).numpy()  # noisy diagonal, then the confusion
    prepared = vn.noisy_populations(kind, x, w, model).detach().numpy()
    ours = vn.sample(kind, x, w, shots, noise=model, seed=12).numpy()
    assert verdict(ours, measured) == {"joint": True, "marginal": True, "covariance": True}
    # the hardware procedure, literally: draw the prepared bitstring, flip each bit per shot
    rng = np.random.default_rng(13)
    index = np.stack([rng.choice(len(p), size=shots, p=p / p.sum()) for p in np.clip(prepared, 0, None)])
    bits = ((index[..., None] >> np.arange(n - 1, -1, -1)) & 1).astype(np.uint8)
    flip = rng.random(bits.shape) < np.where(bits == 1, 0.12, 0.05)
    literal = bits ^ flip.astype(np.uint8)
    assert verdict(literal, measured) == {"joint": True, "marginal": True, "covariance": True}
    assert two_sample_chi2(counts_from_bits(ours), counts_from_bits(literal), measured, shots) < JOINT
    # planted: the readout error forgotten
    forgot = vn.sample(kind, x, w, shots, noise=vn.NoiseModel(0.01, 0.03, 0.02, 0.02), seed=12).numpy()
    assert not verdict(forgot, measured)["joint"]
    # and the shot means go to the exact noisy expectations
    exact = vn.expectations(kind, x, w, noise=model)
    est = vn.expectations(kind, x.repeat(20, 1), w, shots=shots, noise=model, seed=14).reshape(20, 6, n).mean(0)
    se = torch.sqrt((1 - exact ** 2) / (shots * 20))
    assert float(((est - exact) / se).abs().max()) < 5


# ----------------------------------------------------------------------------- the VQCHead hook

def _todays_logits(head, features):
    """What VQCHead.forward computed before the hook: the same fused calls, made directly."""
    if (head.kind == "amplitude" and torch.is_grad_enabled() and head.weights.requires_grad
            and circuit_c.usable(features, head.weights)):
        return head.readout(circuit_c.circuit("amplitude_raw", features, head.weights))
    inputs = head.circuit_inputs(features)
    if not torch.is_grad_enabled():
        return head.readout(fused.infer(head.kind, inputs, head.weights))
    run = fused.angle_circuit if head.kind == "angle" else fused.amplitude_circuit
    return head.readout(run(inputs, head.weights))


@pytest.mark.parametrize("kind", QUBITS)
def test_a_head_without_shots_or_noise_gives_todays_logits(kind):
    torch.manual_seed(0)
    head = make_head(kind, 3)
    features = torch.relu(torch.randn(6, 512))
    assert head.shots is None and head.noise is None and head.generator is None
    for zero in (None, vn.NoiseModel()):
        head.noise = zero
        with torch.no_grad():
            assert torch.equal(head(features), _todays_logits(head, features))
        assert torch.equal(head(features), _todays_logits(head, features))  # the training path


@pytest.mark.parametrize("kind", QUBITS)
def test_a_head_with_shots_or_noise_uses_them(kind):
    torch.manual_seed(1)
    head = make_head(kind, 2)
    features = torch.relu(torch.randn(4, 512))
    with torch.no_grad():
        exact = head(features)
        inputs = head.circuit_inputs(features)
    head.shots, head.generator = 256, torch.Generator().manual_seed(4)
    with torch.no_grad():
        shot = head(features)
    assert not torch.equal(shot, exact)
    expected = head.readout(vn.expectations(kind, inputs, head.weights.detach(), shots=256, seed=4))
    assert torch.allclose(shot, expected, atol=1e-6)  # float32 rounding of the readout layer only
    head.shots, head.noise = None, vn.NoiseModel(0.01, 0.02, 0.01, 0.01, (0.02, 0.02))
    logits = head(features)  # training path: vkd_policy.noise.train_expectations
    assert not torch.allclose(logits, exact, atol=1e-4)
    logits.sum().backward()
    assert head.weights.grad is not None and float(head.weights.grad.abs().sum()) > 0
    # the gradient is the density matrix's (autograd through every sample's rho), parameters and inputs alike
    head.zero_grad()
    probe = torch.randn(4, 2, generator=torch.Generator().manual_seed(2))
    (head(features) * probe).sum().backward()
    ours = [p.grad.clone() for p in head.parameters()]
    head.zero_grad()
    inputs = head.circuit_inputs(features)
    p = vn.readout_populations(vn.noisy_populations(kind, inputs, head.weights, head.noise), head.noise)
    (head.readout((p @ fused.z_signs(head.n_qubits).to(p.dtype)).float()) * probe).sum().backward()
    for a, b in zip(ours, [p.grad for p in head.parameters()]):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)


def _dm_z(kind, x, w, model):
    p = vn.readout_populations(vn.noisy_populations(kind, x, w, model), model)
    return p @ fused.z_signs(QUBITS[kind]).to(p.dtype)


@pytest.mark.parametrize("kind", QUBITS)
def test_training_through_noise_and_shots_has_the_exact_noisy_gradient(kind):
    """train_expectations: the forward values are the read-out's (the shot estimate with the same generator, or
    the exact noisy <Z>); the gradient, for inputs and weights, is autograd's through the per-sample density
    matrix (float64, 1e-12), for a uniform and a per-wire model; without gate noise under shots it is the fused
    circuit's gradient."""
    n = QUBITS[kind]
    w, x = weights_for(n, 31), inputs_for(kind, 5, 31)
    probe = torch.randn(5, n, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    rng = np.random.default_rng(8)
    local = vn.LocalNoiseModel(one_qubit=rng.uniform(0, 0.05, (n, 3)).tolist(),
                               two_qubit=rng.uniform(0, 0.05, (2, n, 7)).tolist(),
                               readout=rng.uniform(0, 0.05, (n, 2)).tolist())

    def grads(fn):
        xg, wg = x.clone().requires_grad_(True), w.clone().requires_grad_(True)
        z = fn(xg, wg)
        return (z.detach(), *torch.autograd.grad((z * probe).sum(), (xg, wg)))

    for model in (vn.NoiseModel.parse("depol=0.02,depol2=0.04,amp=0.03,phase=0.02,readout=0.04/0.01"), local):
        z_ref, gx_ref, gw_ref = grads(lambda a, b: _dm_z(kind, a, b, model))
        z, gx, gw = grads(lambda a, b: vn.train_expectations(kind, a, b, noise=model))
        assert (z - z_ref).abs().max() < 1e-12 and (gx - gx_ref).abs().max() < 1e-12 and (gw - gw_ref).abs().max() < 1e-12
        z, gx, gw = grads(lambda a, b: vn.train_expectations(kind, a, b, shots=32, noise=model,
                                                             generator=torch.Generator().manual_seed(3)))
        assert torch.equal(z, vn.expectations(kind, x, w, shots=32, noise=model, generator=torch.Generator().manual_seed(3)))
        assert (z - z_ref).abs().max() > 1e-3  # the forward is the shot estimate
        assert (gx - gx_ref).abs().max() < 1e-12 and (gw - gw_ref).abs().max() < 1e-12
    readout = vn.NoiseModel(readout=(0.05, 0.02))  # no gate noise: the fused gradient, read through the confusion
    z, gx, gw = grads(lambda a, b: vn.train_expectations(kind, a, b, shots=32, noise=readout, generator=torch.Generator()))
    _, gx_ref, gw_ref = grads(lambda a, b: vn.readout_expectations(vn.exact(kind, a, b), readout))
    assert (gx - gx_ref).abs().max() < 1e-10 and (gw - gw_ref).abs().max() < 1e-10


# ----------------------------------------------------------------------------- the CLI

def test_bench_noise_is_a_cli_command_and_a_bad_noise_spec_is_a_user_error(capsys):
    from vkd_train.cli.main import build_parser, main

    args = build_parser().parse_args(["bench", "noise", "--samples", "2", "--seed", "3", "--json",
                                      "--noise", "depol=0.01"])
    assert (args.samples, args.seed, args.json, args.noise) == (2, 3, True, "depol=0.01")
    assert main(["bench", "noise", "--noise", "depol=0.01,bogus=3"]) == 2
    assert "'bogus'" in capsys.readouterr().err
    assert main(["bench", "noise", "--noise", "readout=0.1"]) == 2  # nothing for the density matrix to compare
