"""The five student heads of the paper (Section 4.2) and the teacher head, as torch modules.

``make_head(name, n_actions, backend=...)`` maps features [B, 512] to logits [B, A]:

==========  =======================================================  =========  =========
name        structure                                                params A=2 params A=3
==========  =======================================================  =========  =========
d512        512 -> 64 (ReLU) -> A                                    32962      33027
d16         512 -> 16 (linear bottleneck) -> 64 (ReLU) -> A          9426       9491
d8          512 -> 8 (linear bottleneck) -> 64 (ReLU) -> A           4810       4875
angle       512 -> 8, angles, 8-qubit VQC, <Z> x 8, 8 -> A           4154       4163
amplitude   amplitude-embed 512 into 9 qubits, VQC, <Z> x 9, 9 -> A  56         66
==========  =======================================================  =========  =========

The VQC (both heads): embedding, then 2 layers of RY then RZ on every qubit followed by a CNOT
ring CNOT(q, q+1 mod n), then <Z_q> on every qubit. Weights have shape (2, n_qubits, 2), last
axis (RY, RZ).

**Angle scaling.** The 8 bottleneck outputs z become angles theta = pi * tanh(z): bounded to
(-pi, pi), so no two very different pre-activations alias to the same rotation (RY is 2pi-periodic
in the state up to sign), smooth with gradient pi at 0 so small initial pre-activations already
span a useful range, and the full Bloch meridian is reachable.

**All-zero features into the amplitude head.** NatureCNN ends with a ReLU, so phi = 0 can happen,
and AmplitudeEmbedding's normalisation then divides by zero (NaN). Rule: a feature vector whose L2
norm is below 1e-12 embeds as the uniform superposition (every amplitude 1/sqrt(512)); any other
vector is divided by its norm. ``circuit_inputs`` returns exactly the vector handed to
AmplitudeEmbedding (already normalised; ``normalize=True`` on it is then a no-op).

Backends for the VQC heads: ``fused`` (default; vkd's own batched torch simulation, exact),
``default.qubit`` (PennyLane, backprop, broadcast) and ``lightning.qubit`` (PennyLane, adjoint,
one circuit per sample: the paper's).
"""
from __future__ import annotations

import math
import time

import torch
from torch import nn

from vkd_policy import circuit_c, fused

FEATURES = 512
HEAD_NAMES = ("d512", "d16", "d8", "angle", "amplitude")
BACKENDS = ("fused", "default.qubit", "lightning.qubit")
ZERO_NORM = 1e-12


class ClassicalHead(nn.Module):
    """[optional linear bottleneck] -> Linear(., 64) -> ReLU -> Linear(64, A)."""

    def __init__(self, n_actions: int, bottleneck: int | None):
        super().__init__()
        width = bottleneck or FEATURES
        self.bottleneck = nn.Linear(FEATURES, bottleneck) if bottleneck else nn.Identity()
        self.mlp = nn.Sequential(nn.Linear(width, 64), nn.ReLU(), nn.Linear(64, n_actions))
        self.quantum_seconds = 0.0

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.bottleneck(features))


class TeacherHead(nn.Module):
    """The teacher's policy layer (SB3 CnnPolicy's ``action_net``): Linear(512, A)."""

    def __init__(self, n_actions: int):
        super().__init__()
        self.action_net = nn.Linear(FEATURES, n_actions)
        self.quantum_seconds = 0.0

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.action_net(features)


def circuit(kind: str, n_qubits: int):
    """The one circuit definition: a PennyLane quantum function of (inputs, weights)."""
    import pennylane as qml

    def qfunc(inputs, weights):
        if kind == "angle":
            qml.AngleEmbedding(inputs, wires=range(n_qubits), rotation="Y")
        else:
            qml.AmplitudeEmbedding(inputs, wires=range(n_qubits), normalize=True)
        for layer in range(fused.LAYERS):
            for q in range(n_qubits):
                qml.RY(weights[layer, q, 0], wires=q)
                qml.RZ(weights[layer, q, 1], wires=q)
            for q in range(n_qubits):
                qml.CNOT(wires=[q, (q + 1) % n_qubits])
        return [qml.expval(qml.PauliZ(q)) for q in range(n_qubits)]

    return qfunc


def make_qnode(kind: str, n_qubits: int, device: str = "lightning.qubit"):
    import pennylane as qml

    diff = "adjoint" if device == "lightning.qubit" else "backprop"
    return qml.QNode(circuit(kind, n_qubits), qml.device(device, wires=n_qubits), interface="torch", diff_method=diff)


class VQCHead(nn.Module):
    """Angle (8 qubits, learned 512 -> 8 bottleneck) or amplitude (9 qubits) VQC head."""

    def __init__(self, kind: str, n_actions: int, backend: str = "fused"):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.kind, self.backend = kind, backend
        self.n_qubits = 8 if kind == "angle" else int(math.log2(FEATURES))
        self.pre = nn.Linear(FEATURES, self.n_qubits) if kind == "angle" else None
        self.weights = nn.Parameter(torch.rand(fused.LAYERS, self.n_qubits, 2) * 2 * math.pi)
        self.readout = nn.Linear(self.n_qubits, n_actions)
        self._qnode = None
        self.quantum_seconds = 0.0  # wall time spent inside the circuit simulation (forward)
        # hardware-like read-out (vkd_policy.noise, whatever the backend) when set: shots (an int: <Z> from
        # that many joint samples, drawn with ``generator`` or torch's global one) and/or noise (a
        # noise.NoiseModel); None (the default) keeps the exact path above unchanged
        self.shots, self.noise, self.generator = None, None, None

    @property
    def qnode(self):
        """The PennyLane QNode of this head's circuit, ``qnode(inputs, weights)``.

        On the backend's device for PennyLane backends; on ``lightning.qubit`` for ``fused``."""
        if self._qnode is None:
            device = self.backend if self.backend != "fused" else "lightning.qubit"
            self._qnode = make_qnode(self.kind, self.n_qubits, device)
        return self._qnode

    def circuit_inputs(self, features: torch.Tensor) -> torch.Tensor:
        """What enters the embedding: angles pi*tanh(pre(phi)), or the normalised phi."""
        if self.kind == "angle":
            return math.pi * torch.tanh(self.pre(features))
        norm = features.norm(dim=-1, keepdim=True)
        state = features / norm.clamp_min(ZERO_NORM)
        zero = norm < ZERO_NORM
        if bool(zero.any()):  # rare: only then the (slower) select
            state = torch.where(zero, torch.full_like(features, 1.0 / math.sqrt(features.shape[-1])), state)
        return state

    def _hardware(self) -> bool:
        """Whether shots or a non-zero noise model are set (then vkd_policy.noise simulates the read-out)."""
        noise = getattr(self, "noise", None)
        return getattr(self, "shots", None) is not None or (noise is not None and not noise.is_zero)

    def expectations(self, inputs: torch.Tensor) -> torch.Tensor:
        """<Z_q> for circuit inputs [B, .] -> [B, n_qubits], on this head's backend (or with shots/noise)."""
        if self._hardware():
            from vkd_policy import noise

            weights = self.weights.to(inputs.dtype)
            if torch.is_grad_enabled() and (inputs.requires_grad or weights.requires_grad):
                # training (noise-aware distillation): the same read-out forward, the exact noisy gradient back
                return noise.train_expectations(self.kind, inputs, weights, shots=self.shots, noise=self.noise,
                                                generator=self.generator)
            return noise.expectations(self.kind, inputs, weights, shots=self.shots, noise=self.noise,
                                      generator=self.generator)
        if self.backend == "fused":
            if not torch.is_grad_enabled() or not (inputs.requires_grad or self.weights.requires_grad):
                # inference: the compiled map (cached per weights version), 3 ops instead of ~30
                weights = self.weights if self.weights.dtype == inputs.dtype else self._weights_as(inputs.dtype)
                return fused.infer(self.kind, inputs, weights)
            run = fused.angle_circuit if self.kind == "angle" else fused.amplitude_circuit
            return run(inputs, self.weights.to(inputs.dtype))
        weights = self.weights.to(inputs.dtype)
        if self.backend == "default.qubit":
            return torch.stack(list(self.qnode(inputs, weights)), dim=-1).to(inputs.dtype)
        # lightning.qubit runs one circuit per sample anyway (and AmplitudeEmbedding does not
        # broadcast torch batches there, PennyLane issue 7325): loop explicitly.
        rows = [torch.stack(list(self.qnode(x, weights))) for x in inputs]
        return torch.stack(rows).to(inputs.dtype)

    def _weights_as(self, dtype: torch.dtype) -> torch.Tensor:
        """The weights in another dtype, converted once per weights version (the compiled map's cache key)."""
        source = self.weights.detach()  # held below: its storage stays alive, so equal addresses mean the same values
        cached = getattr(self, "_converted", None)
        if (cached is None or cached[0].data_ptr() != source.data_ptr() or cached[1] != source._version
                or cached[2].dtype != dtype):
            self._converted = cached = (source, source._version, source.to(dtype))
        return cached[2]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if (self.kind == "amplitude" and self.backend == "fused" and torch.is_grad_enabled() and not features.requires_grad
                and self.weights.requires_grad and circuit_c.usable(features, self.weights) and not self._hardware()):
            # training on a frozen encoder's features: the C kernel normalises them itself (same rule
            # as circuit_inputs), which saves the three torch ops of circuit_inputs per step
            start = time.perf_counter()
            z = circuit_c.circuit("amplitude_raw", features, self.weights)
        else:
            inputs = self.circuit_inputs(features)
            start = time.perf_counter()
            z = self.expectations(inputs)
        self.quantum_seconds += time.perf_counter() - start
        return self.readout(z)


def make_head(name: str, n_actions: int, backend: str = "fused") -> nn.Module:
    """A head mapping features [B, 512] to logits [B, n_actions]; ``name`` in d512|d16|d8|angle|amplitude
    (or ``teacher``, the teacher's own linear policy layer)."""
    if name == "d512":
        return ClassicalHead(n_actions, None)
    if name == "d16":
        return ClassicalHead(n_actions, 16)
    if name == "d8":
        return ClassicalHead(n_actions, 8)
    if name in ("angle", "amplitude"):
        return VQCHead(name, n_actions, backend)
    if name == "teacher":
        return TeacherHead(n_actions)
    raise ValueError(f"unknown head {name!r}: expected one of {', '.join(HEAD_NAMES)} (or teacher)")


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
