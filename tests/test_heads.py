"""The five heads: parameter counts of Table 3, the fused simulator against PennyLane's own
simulators (outputs and every gradient), the public API, and the all-zero amplitude rule."""
from __future__ import annotations

import math

import pytest
import torch

from vkd_policy import make_head, count_parameters
from vkd_policy.heads import make_qnode

# Table 3's counts (A = 2 CartPole, A = 3 Acrobot) and the same layout for LunarLander's A = 4: each
# action adds one output row, 64 + 1 on the classical heads (their last hidden layer is 64 wide),
# 8 + 1 on Angle (8 qubits read out) and 9 + 1 on Amplitude (9 qubits)
TABLE3 = {2: [32962, 9426, 4810, 4154, 56], 3: [33027, 9491, 4875, 4163, 66], 4: [33092, 9556, 4940, 4172, 76]}
NAMES = ["d512", "d16", "d8", "angle", "amplitude"]


@pytest.mark.parametrize("n_actions", [2, 3, 4])
def test_trainable_parameters_equal_table3(n_actions):
    assert [count_parameters(make_head(n, n_actions)) for n in NAMES] == TABLE3[n_actions]


@pytest.mark.parametrize("name", NAMES)
def test_heads_map_features_to_logits(name):
    head = make_head(name, 3)
    assert head(torch.rand(5, 512)).shape == (5, 3)


def _grads(head, features, coeffs):
    head.zero_grad()
    (head(features) * coeffs).sum().backward()
    return {n: p.grad.detach().clone() for n, p in head.named_parameters()}


@pytest.mark.parametrize("impl", ["c", "torch"])
@pytest.mark.parametrize("kind", ["angle", "amplitude"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_equals_lightning_outputs_and_gradients_float64(kind, seed, impl, monkeypatch):
    monkeypatch.setenv("VKD_FUSED", impl)  # both implementations of the fused simulation
    torch.manual_seed(seed)
    fused_head = make_head(kind, 3, backend="fused").double()
    light_head = make_head(kind, 3, backend="lightning.qubit").double()
    light_head.load_state_dict(fused_head.state_dict())
    features = torch.relu(torch.randn(4, 512, dtype=torch.float64)) * 3
    coeffs = torch.randn(4, 3, dtype=torch.float64)
    out_f, out_l = fused_head(features), light_head(features)
    torch.testing.assert_close(out_f, out_l, atol=1e-5, rtol=0)
    g_f, g_l = _grads(fused_head, features, coeffs), _grads(light_head, features, coeffs)
    assert set(g_f) == {n for n, _ in fused_head.named_parameters()}  # every trainable parameter
    for name in g_f:
        assert g_f[name].abs().sum() > 0, name
        torch.testing.assert_close(g_f[name], g_l[name], atol=1e-5, rtol=0, msg=name)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_c_kernels_equal_the_torch_simulation_outputs_and_every_gradient(kind, dtype, monkeypatch):
    from vkd_policy import circuit_c, fused

    assert circuit_c.library() is not None, "the C kernels did not build (is a C compiler installed?)"
    torch.manual_seed(3)
    n, batch = (8, 37) if kind == "angle" else (9, 37)  # 37: a full tile of 32 and a partial one
    if kind == "angle":
        inputs = torch.rand(batch, n, dtype=dtype) * 2 * math.pi - math.pi
    else:
        inputs = torch.relu(torch.randn(batch, 512, dtype=dtype))
        inputs[5] = 1 / math.sqrt(512)  # the uniform state (the all-zero rule's embedding)
        inputs = inputs / inputs.norm(dim=1, keepdim=True)
    weights = torch.rand(2, n, 2, dtype=dtype) * 2 * math.pi
    coeffs = torch.randn(batch, n, dtype=dtype)
    results = []
    for run in (lambda x, w: circuit_c.circuit(kind, x, w),
                fused.angle_circuit_torch if kind == "angle" else fused.amplitude_circuit_torch):
        x, w = inputs.clone().requires_grad_(), weights.clone().requires_grad_()
        out = run(x, w)
        (out * coeffs).sum().backward()
        results.append((out.detach(), w.grad, x.grad))
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for got, want in zip(*results):
        assert got.dtype == dtype
        torch.testing.assert_close(got, want, atol=tol * max(1.0, want.abs().max().item()), rtol=0)
    assert results[0][1][1, :, 1].abs().max() == 0  # the last RZ layer cancels in <Z>
    # a second backward through the same graph recomputes the states (the saved ones went back to the pool)
    x, w = inputs.clone().requires_grad_(), weights.clone().requires_grad_()
    out = circuit_c.circuit(kind, x, w)
    (out * coeffs).sum().backward(retain_graph=True)
    first = (w.grad.clone(), x.grad.clone())
    w.grad, x.grad = None, None
    (out * coeffs).sum().backward()
    assert torch.equal(w.grad, first[0]) and torch.equal(x.grad, first[1])
    monkeypatch.setenv("VKD_FUSED", "torch")
    assert not circuit_c.usable(inputs, weights)  # the switch to the torch path works


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_c_kernels_on_several_threads_equal_one_thread_and_repeat_exactly(kind, monkeypatch):
    from vkd_policy import circuit_c

    torch.manual_seed(4)
    n = 8 if kind == "angle" else 9
    inputs = torch.rand(100, n) * 3 if kind == "angle" else torch.nn.functional.normalize(torch.rand(100, 512), dim=1)
    weights = torch.rand(2, n, 2) * 6
    coeffs = torch.randn(100, n)
    results = {}
    for threads in (1, 3, 3):
        monkeypatch.setattr(circuit_c, "THREADS", threads)
        x, w = inputs.clone().requires_grad_(), weights.clone().requires_grad_()
        out = circuit_c.circuit(kind, x, w)
        (out * coeffs).sum().backward()
        results.setdefault(threads, []).append((out.detach(), w.grad, x.grad))
    for got, want in zip(results[3][0], results[1][0]):  # tiles split over threads: same up to rounding
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    for got, want in zip(results[3][0], results[3][1]):  # same threads, same numbers
        assert torch.equal(got, want)


def _circuit_on_two_threads(kind_inputs_weights):
    from vkd_policy import circuit_c

    kind, inputs, weights = kind_inputs_weights
    before, circuit_c.THREADS = circuit_c.THREADS, 2
    try:
        w = weights.clone().requires_grad_()
        out = circuit_c.circuit(kind, inputs, w)
        out.sum().backward()
        return out.detach(), w.grad
    finally:
        circuit_c.THREADS = before


def test_c_kernel_threads_work_in_a_forked_child_after_the_parent_used_them():
    """Sweeps fork worker processes: a child inherits none of the parent's kernel worker threads and
    must neither wait for them nor compute less."""
    import multiprocessing

    torch.manual_seed(6)
    job = ("amplitude", torch.nn.functional.normalize(torch.rand(100, 512), dim=1), torch.rand(2, 9, 2) * 6)
    here = _circuit_on_two_threads(job)  # the parent's workers exist now
    with multiprocessing.get_context("fork").Pool(1) as pool:
        there = pool.apply_async(_circuit_on_two_threads, (job,)).get(timeout=120)
    for a, b in zip(here, there):
        assert torch.equal(a, b)


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_fused_equals_default_qubit_backprop_on_a_batch(kind):
    torch.manual_seed(7)
    head = make_head(kind, 2).double()
    inputs = head.circuit_inputs(torch.rand(16, 512, dtype=torch.float64))
    qnode = make_qnode(kind, head.n_qubits, "default.qubit")
    reference = torch.stack(list(qnode(inputs, head.weights)), dim=-1)
    torch.testing.assert_close(head.expectations(inputs), reference, atol=1e-10, rtol=0)


def test_public_api_of_the_vqc_heads():
    angle = make_head("angle", 2)
    assert angle.weights.shape == (2, 8, 2) and angle.readout.in_features == 8
    phi = torch.rand(3, 512)
    theta = angle.circuit_inputs(phi)
    assert theta.shape == (3, 8) and theta.abs().max() < math.pi
    out = angle.qnode(theta[0].double(), angle.weights.double())
    assert len(out) == 8
    amp = make_head("amplitude", 3)
    assert amp.weights.shape == (2, 9, 2) and amp.readout.in_features == 9
    psi = amp.circuit_inputs(phi)
    torch.testing.assert_close(psi.norm(dim=1), torch.ones(3))


def test_all_zero_features_into_the_amplitude_head_give_the_uniform_state_not_nan():
    amp = make_head("amplitude", 2)
    zero = torch.zeros(2, 512)
    psi = amp.circuit_inputs(zero)
    torch.testing.assert_close(psi, torch.full((2, 512), 1 / math.sqrt(512)))
    logits = amp(zero)
    assert torch.isfinite(logits).all()
    (logits.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in amp.parameters())
    mixed = torch.rand(3, 512)
    mixed[1] = 0  # one zero row in a batch: only that row becomes uniform
    psi = amp.circuit_inputs(mixed)
    torch.testing.assert_close(psi[1], torch.full((512,), 1 / math.sqrt(512)))
    torch.testing.assert_close(psi[[0, 2]], mixed[[0, 2]] / mixed[[0, 2]].norm(dim=1, keepdim=True))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_amplitude_training_path_normalising_in_the_kernel_equals_circuit_inputs_then_the_circuit(dtype):
    """Training on frozen features, the amplitude head hands the raw features to the C kernel, which
    normalises them (zero rule included): same logits and weight gradients as the explicit path."""
    from vkd_policy import circuit_c, fused

    torch.manual_seed(5)
    head = make_head("amplitude", 3).to(dtype)
    features = torch.relu(torch.randn(45, 512, dtype=dtype)) * 4  # a full tile and a partial one
    features[[2, 40]] = 0  # zero rows, in both tiles
    features[7] *= 1e-6
    coeffs = torch.randn(45, 3, dtype=dtype)
    calls = []
    real = circuit_c.CircuitFunction.apply
    try:
        circuit_c.CircuitFunction.apply = lambda kind, *a: calls.append(kind) or real(kind, *a)
        out = head(features)
    finally:
        circuit_c.CircuitFunction.apply = real
    assert calls == ["amplitude_raw"]  # the kernel path ran
    (out * coeffs).sum().backward()
    got = (out.detach(), head.weights.grad.clone(), head.readout.weight.grad.clone())
    head.zero_grad()
    z = fused.amplitude_circuit(head.circuit_inputs(features), head.weights)
    want_out = head.readout(z)
    (want_out * coeffs).sum().backward()
    want = (want_out.detach(), head.weights.grad, head.readout.weight.grad)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, atol=tol * max(1.0, w.abs().max().item()), rtol=0)
    assert torch.isfinite(got[1]).all()
    with pytest.raises(ValueError, match="no input gradient"):
        circuit_c.circuit("amplitude_raw", features.clone().requires_grad_(), head.weights)


def test_unknown_head_or_backend_is_refused():
    with pytest.raises(ValueError, match="unknown head"):
        make_head("d4", 2)
    with pytest.raises(ValueError, match="backend"):
        make_head("angle", 2, backend="qiskit")


def _on_lightning(head, features):
    """The head's logits with its circuit run by PennyLane's lightning.qubit, sample by sample."""
    with torch.no_grad():
        z = torch.stack([torch.stack(list(head.qnode(x, head.weights))) for x in head.circuit_inputs(features)])
        return head.readout(z.to(features.dtype))


@pytest.mark.parametrize("kind", ["angle", "amplitude"])
def test_inference_through_the_compiled_map_equals_the_training_path_and_follows_every_update(kind):
    torch.manual_seed(5)
    head = make_head(kind, 3).double()
    features = torch.relu(torch.randn(6, 512, dtype=torch.float64))
    opt = torch.optim.Adam(head.parameters(), lr=0.05)
    for _ in range(3):
        with torch.no_grad():
            compiled = head(features)  # no gradients: the cached compiled map
        trained = head(features)  # gradients: the structured circuit
        torch.testing.assert_close(compiled, trained.detach(), rtol=0, atol=1e-12)
        torch.testing.assert_close(compiled, _on_lightning(head, features), rtol=0, atol=1e-7)
        trained.sum().backward()
        opt.step()  # an in-place update: the next no-grad call must not reuse the old map
        opt.zero_grad()
    head.load_state_dict({k: v + 0.3 for k, v in head.state_dict().items()})
    with torch.no_grad():
        torch.testing.assert_close(head(features), _on_lightning(head, features), rtol=0, atol=1e-7)
