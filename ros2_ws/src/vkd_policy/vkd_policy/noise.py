"""Shots and noise for the VQC heads: the same circuit as :mod:`vkd_policy.fused`, read out as hardware does.

``expectations(kind, inputs, weights, shots=None, noise=None, generator=None, seed=None) -> [B, n]``:

* ``shots=None, noise=None`` (or an all-zero :class:`NoiseModel`): the existing exact fused path,
  unchanged (the same call :class:`vkd_policy.heads.VQCHead` makes: ``fused.infer`` without
  gradients, ``fused.angle_circuit`` / ``fused.amplitude_circuit`` with them).
* ``shots=N``: N joint computational-basis samples of all qubits together, drawn from the final
  state's |psi|^2 (as counts per bitstring, Multinomial(N, |psi|^2), :func:`draw_counts`); each <Z_q>
  is the mean of (-1)^bit_q over the same N samples, so the estimates are correlated as on hardware.
  Seeded: a ``torch.Generator`` or ``seed`` (same seed, same numbers); neither: torch's global
  generator. :func:`sample` returns the bitstrings themselves [B, N, n], those counts in a random
  shot order.
* ``noise=NoiseModel(...)``: exact noisy expectations from the density matrix (below), then the
  readout confusion. With ``shots`` too: bitstrings drawn from the noisy diagonal pushed through the
  readout confusion, which is, in distribution, drawing the prepared bitstring and then flipping each
  of its bits per shot (P(read 1 | 0) = p01, P(read 0 | 1) = p10) independently.

**The channel rule** (one rule, the same in :func:`reference_operations`, the PennyLane ``default.mixed``
circuit the tests compare with): after every gate of the circuit of :func:`vkd_policy.heads.circuit`,
on the wires the gate acted on,

* a 1-qubit gate (RY, RZ, and the angle embedding's RY): DepolarizingChannel(p1), then
  AmplitudeDamping(gamma), then PhaseDamping(lambda);
* a CNOT(a, b): the 2-qubit depolarising channel (1 - p2) rho + p2/15 sum_{P != II} P rho P on (a, b),
  then AmplitudeDamping, PhaseDamping on a, then on b;
* the amplitude embedding is a state preparation, taken as ideal (no channel after it);
* readout: the per-qubit confusion [[1 - p01, p10], [p01, 1 - p10]] on the final populations
  (<Z> -> (1 - p01 - p10) <Z> + (p10 - p01) per qubit).

**Per-wire strengths** (:class:`LocalNoiseModel`): the same channels in the same places, each wire and each
CNOT of the rings with its own strengths, an optional channel after the embedding, an optional 1-qubit
depolarising channel per wire after each CNOT, and optionally the frame of each CNOT's per-wire channels (on
hardware a CNOT is a native gate between 1-qubit gates, a CZ between Hadamards on the target); what :func:`vkd_policy.device.effective_model` derives from a
device's calibration. ``NoiseModel.local(n)`` is a NoiseModel in that form (same numbers).

**The density-matrix simulation.** rho is kept as a [B, 4^n] tensor in an interleaved layout: one
base-4 digit 2 r_q + c_q per qubit (row bit, column bit), so a channel on one qubit or on two
neighbouring qubits is one matrix product of its superoperator (4 x 4 or 16 x 16) with a view of rho,
no transposes, never a 2^n x 2^n superoperator. Gates and their channels are composed into one
superoperator; the single-qubit layers are folded into the CNOT ring's 16 x 16 factors, so the whole
full-matrix part is n products (plus one axis roll for the ring's wrap-around CNOT(n-1, 0)). After the
second layer's RY the rest (RZ and its channels, the last CNOT ring with its channels, readout) maps
populations to populations (checked: no coherence feeds a population), so it runs on the diagonal
alone, 2^n numbers per sample. Samples go through in chunks of about 2 MB of rho, so each pass stays
in cache. All torch ops: differentiable with autograd (inputs and weights).

**Exact noisy <Z> at inference** (:func:`heisenberg_expectations`, what :func:`expectations` runs without
shots when no gradient is wanted). From where the ring starts to the read-out <Z_q>, the noisy circuit is
a linear map that does not depend on the input; so each <Z_q> is a fixed linear functional of that
starting vec(rho), computed once per (weights, model) by differentiating the map (its own gradient) and
cached. A frame then costs x^T M_q x for the amplitude head (its starting state is x x^T) and one
product with the embedding's product state for the angle head (layer 1 moved into the map), not a
density-matrix simulation: 40-60x faster for the amplitude head, ~15x for the angle head, equal to the
density matrix to ~1e-15 (``tests/test_noise.py``). Finite shots still need the whole noisy diagonal,
so they run the density matrix.

Verification (``tests/test_noise.py``): noisy expectations against PennyLane ``default.mixed`` with
the same channels, both heads, to 1e-6 in float64; shots against exact probabilities and PennyLane's
own ``default.qubit`` shot sampling with joint-distribution and correlation statistics that catch
planted wrong samplers.
"""
from __future__ import annotations

import functools
import itertools
import math
import numbers
from dataclasses import dataclass, fields

import numpy as np
import torch

from vkd_policy import fused

# ----------------------------------------------------------------------------- the noise model

_KEYS = {  # spec key -> field (the field names work as keys too)
    "depol": "depolarizing_1q", "depol1": "depolarizing_1q", "depolarizing_1q": "depolarizing_1q",
    "depol2": "depolarizing_2q", "depolarizing_2q": "depolarizing_2q",
    "amp": "amplitude_damping", "amplitude_damping": "amplitude_damping",
    "phase": "phase_damping", "phase_damping": "phase_damping",
    "readout": "readout",
}


def _probability(value, name: str) -> float:
    """A float in [0, 1], else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0.0 <= float(value) <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")  # (NaN fails the range too)
    return float(value)


@dataclass(frozen=True)
class NoiseModel:
    """Strengths of the channels of the rule in this module's docstring; all 0 = noiseless.

    depolarizing_1q (p1), depolarizing_2q (p2), amplitude_damping (gamma), phase_damping (lambda):
    per gate. readout = (p01, p10): P(read 1 | prepared 0), P(read 0 | prepared 1), every qubit."""

    depolarizing_1q: float = 0.0
    depolarizing_2q: float = 0.0
    amplitude_damping: float = 0.0
    phase_damping: float = 0.0
    readout: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        for f in fields(self):
            if f.name == "readout":
                continue
            object.__setattr__(self, f.name, _probability(getattr(self, f.name), f.name))
        r = self.readout
        if isinstance(r, (int, float)) and not isinstance(r, bool):
            r = (r, r)
        if isinstance(r, (str, bytes)) or not hasattr(r, "__len__") or len(r) != 2:
            raise ValueError(f"readout must be a pair (p01, p10) of probabilities in [0, 1], got {self.readout!r}")
        object.__setattr__(self, "readout", (_probability(r[0], "readout p01"), _probability(r[1], "readout p10")))

    @property
    def gate_noise(self) -> bool:
        """Whether any channel acts after gates (else only the readout confusion)."""
        return any((self.depolarizing_1q, self.depolarizing_2q, self.amplitude_damping, self.phase_damping))

    @property
    def is_zero(self) -> bool:
        return not self.gate_noise and self.readout == (0.0, 0.0)

    @classmethod
    def parse(cls, spec: str) -> "NoiseModel":
        """``"depol=1e-3,depol2=1e-2,amp=1e-4,phase=1e-4,readout=0.02"`` -> a NoiseModel.

        Keys: depol (or depol1, depolarizing_1q), depol2 (depolarizing_2q), amp (amplitude_damping),
        phase (phase_damping), readout (``P`` for p01 = p10 = P, or ``P01/P10``). Missing keys are 0;
        ``""`` or ``"none"`` is the noiseless model. A ValueError names the bad key or value."""
        values: dict = {}
        text = spec.strip()
        if text.lower() in ("", "none", "0"):
            return cls()
        for item in text.split(","):
            item = item.strip()
            if not item:
                continue
            key, eq, value = item.partition("=")
            key, value = key.strip(), value.strip()
            if not eq or not key:
                raise ValueError(f"noise spec {spec!r}: {item!r} is not KEY=VALUE")
            field = _KEYS.get(key.lower())
            if field is None:
                raise ValueError(f"noise spec {spec!r}: unknown key {key!r} "
                                 f"(expected one of depol, depol2, amp, phase, readout)")
            if field in values:
                raise ValueError(f"noise spec {spec!r}: key {key!r} ({field}) given twice")
            parts = value.split("/") if field == "readout" else [value]
            if field == "readout" and len(parts) not in (1, 2):
                raise ValueError(f"noise spec {spec!r}: readout={value!r} must be P or P01/P10")
            got = []
            for part in parts:
                try:
                    number = float(part)
                except ValueError:
                    raise ValueError(f"noise spec {spec!r}: {key}={value!r} is not a number") from None
                if not (0.0 <= number <= 1.0):
                    raise ValueError(f"noise spec {spec!r}: {key}={value!r} must be a probability in [0, 1]")
                got.append(number)
            values[field] = (got[0], got[-1]) if field == "readout" else got[0]
        return cls(**values)

    def spec(self) -> str:
        """The :meth:`parse` string of this model (non-zero strengths only; ``"none"`` if all are 0)."""
        parts = [f"{k}={getattr(self, f)!r}" for k, f in (("depol", "depolarizing_1q"), ("depol2", "depolarizing_2q"),
                                                          ("amp", "amplitude_damping"), ("phase", "phase_damping"))
                 if getattr(self, f)]
        p01, p10 = self.readout
        if p01 or p10:
            parts.append(f"readout={p01!r}" if p01 == p10 else f"readout={p01!r}/{p10!r}")
        return ",".join(parts) or "none"

    def local(self, n_qubits: int) -> "LocalNoiseModel":
        """The same model as a :class:`LocalNoiseModel` on ``n_qubits`` wires (every wire and CNOT alike)."""
        one = (self.depolarizing_1q, self.amplitude_damping, self.phase_damping)
        two = (self.depolarizing_2q,) + (0.0, *one[1:]) * 2  # no extra depolarising on a or b after a CNOT
        return LocalNoiseModel(one_qubit=(one,) * n_qubits, two_qubit=((two,) * n_qubits,) * fused.LAYERS,
                               readout=(self.readout,) * n_qubits)


def _rows(value, rows: int | None, width: int, name: str) -> tuple:
    """A tuple of ``rows`` tuples of ``width`` probabilities (rows None: any number), else a ValueError naming ``name``."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or (rows is not None and len(value) != rows):
        raise ValueError(f"{name} must be {rows if rows is not None else 'a sequence of'} rows of {width} "
                         f"probabilities, got {value!r}")
    out = []
    for i, row in enumerate(value):
        if isinstance(row, (str, bytes)) or not hasattr(row, "__len__") or len(row) != width:
            raise ValueError(f"{name}[{i}] must be {width} probabilities, got {row!r}")
        out.append(tuple(_probability(v, f"{name}[{i}][{j}]") for j, v in enumerate(row)))
    return tuple(out)


def _layered_pairs(value, n: int, name: str, what: str, dtype, valid, shape: str) -> tuple:
    """LAYERS x n pairs of matrices (``valid(m)`` each, cast to ``dtype``) as nested tuples, else a ValueError
    naming the entry: what ``frames`` and ``between`` of :class:`LocalNoiseModel` hold."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != fused.LAYERS:
        raise ValueError(f"{name} must have {fused.LAYERS} layers of {n} {what} pairs, got {value!r}")
    cast = complex if dtype is np.complex128 else float
    out = []
    for l, layer in enumerate(value):
        if not hasattr(layer, "__len__") or len(layer) != n:
            raise ValueError(f"{name}[{l}] must have {n} {what} pairs")
        row = []
        for k, pair in enumerate(layer):
            try:
                ms = [np.asarray(m, dtype=dtype) for m in pair]
            except (TypeError, ValueError):
                raise ValueError(f"{name}[{l}][{k}] must be two {shape}, got {pair!r}") from None
            if len(ms) != 2 or not all(valid(m) for m in ms):
                raise ValueError(f"{name}[{l}][{k}] must be two {shape}, got {pair!r}")
            row.append(tuple(tuple(tuple(cast(v) for v in r) for r in m) for m in ms))
        out.append(tuple(row))
    return tuple(out)


def _frames(value, n: int) -> tuple:
    """LAYERS x n pairs of 2 x 2 unitaries as nested tuples of complex, else a ValueError naming the entry."""
    return _layered_pairs(value, n, "frames", "(U_a, U_b)", np.complex128,
                          lambda u: u.shape == (2, 2) and np.allclose(u @ u.conj().T, np.eye(2), atol=1e-9),
                          "2 x 2 unitaries")


def _transfers(value, n: int) -> tuple:
    """LAYERS x n pairs of 4 x 4 trace-preserving Pauli transfer matrices as nested tuples of floats."""
    return _layered_pairs(value, n, "between", "(T_a, T_b)", np.float64,
                          lambda t: t.shape == (4, 4) and np.allclose(t[0], [1, 0, 0, 0], atol=1e-12)
                          and bool(np.isfinite(t).all()),
                          "4 x 4 trace-preserving Pauli transfer matrices (first row 1, 0, 0, 0)")


@dataclass(frozen=True)
class LocalNoiseModel:
    """The channel rule of this module with its own strengths on every wire and every CNOT of the rings: what a
    device's calibration gives (:func:`vkd_policy.device.effective_model` derives one). The same channels in
    the same places as :class:`NoiseModel` (``NoiseModel.local(n)`` is that model in this form):

    * ``one_qubit[q] = (p1, gamma, lambda)``: after every 1-qubit gate on wire q (DepolarizingChannel(p1),
      AmplitudeDamping(gamma), PhaseDamping(lambda));
    * ``two_qubit[l][q] = (p2, p1_a, gamma_a, lambda_a, p1_b, gamma_b, lambda_b)``: after CNOT(a, b) =
      CNOT(q, q+1 mod n) of layer l: the 2-qubit depolarising channel on (a, b), then DepolarizingChannel(p1_a),
      AmplitudeDamping(gamma_a), PhaseDamping(lambda_a) on a, then the same on b (NoiseModel's rule has
      p1_a = p1_b = 0; a device's SWAPs between two CNOTs of a wire land there);
    * ``readout[q] = (p01, p10)``: wire q's readout confusion;
    * ``preparation[q] = (p1, gamma, lambda)``: the same three channels on wire q after the embedding (the
      amplitude embedding, or the angle embedding's RY after its own channels): on hardware the amplitude
      head's state preparation is a long circuit of its own; ``()`` (the default) adds nothing there,
      :class:`NoiseModel`'s rule;
    * ``frames[l][q] = (U_a, U_b)``: 2 x 2 unitaries (nested tuples of complex numbers) in whose frame the
      per-wire channels after that CNOT act, U N U^dagger: on hardware a CNOT is a native gate G between
      1-qubit gates, CNOT = (U_a (x) U_b) G (C (x) D), and G's errors fall before U_a, U_b (for a CZ: U_a = I,
      U_b = H); a 2-qubit depolarising channel is the same in any frame, amplitude damping is not.
      ``()`` (the default): no change of frame;
    * ``between[l][q] = (T_a, T_b)``: one more 1-qubit channel on a and on b after that CNOT's own, any channel,
      given by its Pauli transfer matrix (4 x 4 real, T[i][j] = Tr(P_i E(P_j)) / 2 over I, X, Y, Z; first row
      1, 0, 0, 0): what happens to the wires between this CNOT and their next gate (a device's SWAPs). In the
      second ring (simulated on populations) its populations must not read coherences (T[3][1] = T[3][2] = 0);
      ``()``: nothing."""

    one_qubit: tuple
    two_qubit: tuple
    readout: tuple
    preparation: tuple = ()
    frames: tuple = ()
    between: tuple = ()

    def __post_init__(self):
        one = _rows(self.one_qubit, None, 3, "one_qubit")
        n = len(one)
        if n < 1:
            raise ValueError("one_qubit must have a row per wire, got none")
        if (isinstance(self.two_qubit, (str, bytes)) or not hasattr(self.two_qubit, "__len__")
                or len(self.two_qubit) != fused.LAYERS):
            raise ValueError(f"two_qubit must have {fused.LAYERS} layers of {n} CNOTs, got {self.two_qubit!r}")
        two = tuple(_rows(layer, n, 7, f"two_qubit[{l}]") for l, layer in enumerate(self.two_qubit))
        readout = _rows(self.readout, n, 2, "readout")
        prep = _rows(self.preparation, n, 3, "preparation") if len(self.preparation) else ()
        frames = _frames(self.frames, n) if len(self.frames) else ()
        between = _transfers(self.between, n) if len(self.between) else ()
        for name, value in (("one_qubit", one), ("two_qubit", two), ("readout", readout), ("preparation", prep),
                            ("frames", frames), ("between", between)):
            object.__setattr__(self, name, value)

    @property
    def n_qubits(self) -> int:
        return len(self.one_qubit)

    @property
    def gate_noise(self) -> bool:
        """Whether any channel acts after gates (or after the preparation), else only the readout confusion."""
        identity = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
        return any(v for rows in (self.one_qubit, self.preparation, *self.two_qubit) for row in rows for v in row) or \
            any(t != identity for layer in self.between for pair in layer for t in pair)

    @property
    def is_zero(self) -> bool:
        return not self.gate_noise and not any(v for row in self.readout for v in row)


# ----------------------------------------------------------------------------- Kraus operators

_PAULI = {"I": [[1, 0], [0, 1]], "X": [[0, 1], [1, 0]], "Y": [[0, -1j], [1j, 0]], "Z": [[1, 0], [0, -1]]}


def _pauli(name: str, dtype=torch.complex128) -> torch.Tensor:
    return torch.tensor(_PAULI[name], dtype=dtype)


def depolarizing_kraus(p: float, dtype=torch.complex128) -> list[torch.Tensor]:
    """1 qubit, PennyLane's DepolarizingChannel(p): sqrt(1-p) I, sqrt(p/3) X, Y, Z."""
    return [math.sqrt(1 - p) * _pauli("I", dtype)] + [math.sqrt(p / 3) * _pauli(a, dtype) for a in "XYZ"]


def depolarizing_2q_kraus(p: float, dtype=torch.complex128) -> list[torch.Tensor]:
    """2 qubits: sqrt(1-p) II and sqrt(p/15) P for the 15 other two-qubit Paulis (first wire's factor first)."""
    out = []
    for a, b in itertools.product("IXYZ", repeat=2):
        scale = math.sqrt(1 - p) if a + b == "II" else math.sqrt(p / 15)
        out.append(scale * torch.kron(_pauli(a, dtype), _pauli(b, dtype)))
    return out


def amplitude_damping_kraus(gamma: float, dtype=torch.complex128) -> list[torch.Tensor]:
    """PennyLane's AmplitudeDamping(gamma)."""
    return [torch.tensor([[1, 0], [0, math.sqrt(1 - gamma)]], dtype=dtype),
            torch.tensor([[0, math.sqrt(gamma)], [0, 0]], dtype=dtype)]


def phase_damping_kraus(lam: float, dtype=torch.complex128) -> list[torch.Tensor]:
    """PennyLane's PhaseDamping(lambda)."""
    return [torch.tensor([[1, 0], [0, math.sqrt(1 - lam)]], dtype=dtype),
            torch.tensor([[0, 0], [0, math.sqrt(lam)]], dtype=dtype)]


def readout_kraus(p01: float, p10: float, dtype=torch.complex128) -> list[torch.Tensor]:
    """A channel whose effect on populations is the readout confusion (for PennyLane's side):
    |0> -> |1> with p01, |1> -> |0> with p10."""
    return [torch.tensor([[math.sqrt(1 - p01), 0], [0, math.sqrt(1 - p10)]], dtype=dtype),
            torch.tensor([[0, math.sqrt(p10)], [0, 0]], dtype=dtype),
            torch.tensor([[0, 0], [math.sqrt(p01), 0]], dtype=dtype)]


def confusion(model: NoiseModel) -> torch.Tensor:
    """[2, 2] float64: M[read, true] = P(read | true)."""
    p01, p10 = model.readout
    return torch.tensor([[1 - p01, p10], [p01, 1 - p10]], dtype=torch.float64)


def _readout_pairs(model, n: int) -> list[tuple[float, float]]:
    """(p01, p10) of every wire, for either model type (a LocalNoiseModel's must have n wires)."""
    if isinstance(model, LocalNoiseModel):
        if model.n_qubits != n:
            raise ValueError(f"the noise model has {model.n_qubits} wires, the circuit {n}")
        return list(model.readout)
    return [model.readout] * n


# ----------------------------------------------------------------------------- superoperators
# Interleaved layout: a qubit's digit is 2 r + c (row bit r, column bit c of rho); for two qubits
# (a, b) the 16-index is 4 (2 r_a + c_a) + (2 r_b + c_b). S[out, in]: vec(rho') = S vec(rho).


def _unitary_superop(u: torch.Tensor) -> torch.Tensor:
    """[..., 2, 2] -> [..., 4, 4]: rho -> U rho U^dagger, S[(x, y), (a, b)] = U[x, a] conj(U[y, b])."""
    s = u[..., :, None, :, None] * u.conj()[..., None, :, None, :]
    return s.reshape(*u.shape[:-2], 4, 4)


def _kraus_superop_1q(kraus: list[torch.Tensor]) -> torch.Tensor:
    return sum(_unitary_superop(k) for k in kraus)


def _kraus_superop_2q(kraus: list[torch.Tensor]) -> torch.Tensor:
    """Kraus operators [4, 4] on (a, b) (a's bit most significant) -> the interleaved 16 x 16 superoperator."""
    total = 0
    for k in kraus:
        k4 = k.reshape(2, 2, 2, 2)  # [xa, xb, ra, rb]
        # S[xa, ya, xb, yb, ra, ca, rb, cb] = K[xa xb, ra rb] conj K[ya yb, ca cb]
        total = total + torch.einsum("ikmo,jlnp->ijklmnop", k4, k4.conj())
    return total.reshape(16, 16)


_CNOT = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]


class _Channels:
    """The rule's constant superoperators for one (local) model, dtype and device."""

    def __init__(self, model: "LocalNoiseModel", cdtype: torch.dtype, device):
        c = torch.complex128

        def one(kraus_lists):
            s = torch.eye(4, dtype=c)
            for kraus in kraus_lists:
                s = _kraus_superop_1q(kraus) @ s
            return s

        def damping(gamma, lam):
            return [k for k in (amplitude_damping_kraus(gamma) if gamma else None,
                                phase_damping_kraus(lam) if lam else None) if k]

        def after(p1, gamma, lam):  # DepolarizingChannel(p1), AmplitudeDamping(gamma), PhaseDamping(lambda)
            return one(([depolarizing_kraus(p1)] if p1 else []) + damping(gamma, lam))

        cnot = _kraus_superop_2q([torch.tensor(_CNOT, dtype=c)])

        def framed(s, u):  # the channel s in the frame u: u s u^dagger
            if u is None:
                return s
            su = _unitary_superop(torch.tensor(u, dtype=c))
            return su @ s @ su.conj().transpose(0, 1)

        paulis = torch.stack([_pauli(a, c) for a in "IXYZ"])  # [4, 2, 2]
        to_vec = paulis.permute(1, 2, 0).reshape(4, 4) / 2  # [2 r + c, i] = P_i[r, c] / 2
        from_vec = paulis.conj().reshape(4, 4)  # [i, 2 r + c] = conj P_i[r, c]: c_i = Tr(P_i rho)

        def transfer(t):  # a Pauli transfer matrix as a superoperator on vec(rho) (digit 2 r + c)
            return to_vec @ torch.tensor(t, dtype=c) @ from_vec

        def after_cnot(row, frame, then):
            p2, p1_a, gamma_a, lam_a, p1_b, gamma_b, lam_b = row
            two = _kraus_superop_2q(depolarizing_2q_kraus(p2)) @ cnot if p2 else cnot
            u_a, u_b = frame if frame is not None else (None, None)
            a, b = framed(after(p1_a, gamma_a, lam_a), u_a), framed(after(p1_b, gamma_b, lam_b), u_b)
            if then is not None:
                a, b = transfer(then[0]) @ a, transfer(then[1]) @ b
            return torch.kron(a, b) @ two

        def put(t):
            return t.to(cdtype).to(device)

        self.after_1q = put(torch.stack([after(*row) for row in model.one_qubit]))  # [n, 4, 4]: after a wire's 1q gates
        # [LAYERS, n, 16, 16]: CNOT(q, q+1 mod n) of each layer with its channels, a's digit first
        frames = model.frames or ((None,) * model.n_qubits,) * fused.LAYERS
        between = model.between or ((None,) * model.n_qubits,) * fused.LAYERS
        self.cnot = put(torch.stack([torch.stack([after_cnot(row, f, b) for row, f, b in zip(layer, fl, bl)])
                                     for layer, fl, bl in zip(model.two_qubit, frames, between)]))
        prep = model.preparation
        self.prep = put(torch.stack([after(*row) for row in prep])) if prep and any(v for r in prep for v in r) else None


_CHANNELS: dict = {}  # (local model, complex dtype, device) -> _Channels


def _ry_superop(theta: torch.Tensor, cdtype) -> torch.Tensor:
    """[...] angles -> [..., 4, 4] (real entries, in cdtype)."""
    c, s = torch.cos(theta / 2), torch.sin(theta / 2)
    u = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    return _unitary_superop(u).to(cdtype)


def _rz_superop(phi: torch.Tensor, cdtype) -> torch.Tensor:
    """[...] angles -> [..., 4, 4]: diag(1, e^{-i phi}, e^{i phi}, 1)."""
    phase = torch.polar(torch.ones_like(phi), -phi).to(cdtype)
    one = torch.ones_like(phase)
    return torch.diag_embed(torch.stack([one, phase, phase.conj(), one], -1))


def _population_transfer(s: torch.Tensor, qubits: int) -> torch.Tensor:
    """The populations -> populations block of a superoperator (2^k x 2^k, real), after checking that
    no coherence feeds a population (what lets the circuit's tail run on the diagonal alone)."""
    if qubits == 1:
        diag = [0, 3]
    else:
        diag = [12 * a + 3 * b for a in (0, 1) for b in (0, 1)]
    off = [i for i in range(4 ** qubits) if i not in diag]
    rows = s[diag]
    leak = rows[:, off].abs().max() if off else 0.0
    if float(leak) > 1e-12:
        raise AssertionError(f"a coherence feeds a population (|S| = {float(leak):.3g}): the diagonal tail would be wrong")
    return rows[:, diag].real


def _apply(rho: torch.Tensor, s: torch.Tensor, position: int, n: int, width: int) -> torch.Tensor:
    """vec(rho) [B, 4^n] -> the superoperator s (4^width square) on digits position.. position+width-1."""
    d = 4 ** width
    right = 4 ** (n - position - width)
    if right == 1:
        return (rho.reshape(-1, d) @ s.transpose(0, 1)).reshape(rho.shape)
    view = rho.reshape(-1, d, right)
    return torch.matmul(s, view).reshape(rho.shape)


def _apply_populations(p: torch.Tensor, t: torch.Tensor, wires: tuple[int, ...], n: int) -> torch.Tensor:
    """Populations p [B, 2^n] (wire 0 most significant) -> the transfer matrix t on ``wires``."""
    k = len(wires)
    view = p.reshape(-1, *([2] * n))
    out = torch.tensordot(view, t.reshape([2] * (2 * k)), dims=([1 + w for w in wires], list(range(k, 2 * k))))
    # tensordot puts the new axes last: move them back to the wires' places
    out = torch.movedim(out, list(range(out.dim() - k, out.dim())), [1 + w for w in wires])
    return out.reshape(p.shape)


# ----------------------------------------------------------------------------- the exact paths

def _check(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> int:
    if kind not in ("angle", "amplitude"):
        raise ValueError(f"kind must be angle or amplitude, got {kind!r}")
    if weights.dim() != 3 or weights.shape[0] != fused.LAYERS or weights.shape[2] != 2:
        raise ValueError(f"weights must have shape ({fused.LAYERS}, n_qubits, 2), got {tuple(weights.shape)}")
    n = weights.shape[1]
    width = n if kind == "angle" else 2 ** n
    if inputs.dim() != 2 or inputs.shape[1] != width:
        raise ValueError(f"{kind} inputs must have shape [B, {width}] for {n} qubits, got {tuple(inputs.shape)}")
    return n


def exact(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Today's noiseless fused <Z> [B, n], chosen as VQCHead.expectations does (inference: the compiled map)."""
    if not torch.is_grad_enabled() or not (inputs.requires_grad or weights.requires_grad):
        return fused.infer(kind, inputs, weights)
    run = fused.angle_circuit if kind == "angle" else fused.amplitude_circuit
    return run(inputs, weights)


def probabilities(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """|psi|^2 of the noiseless final state [B, 2^n] (wire 0 the most significant bit), no gradient, from
    the fused simulation's state before the last CNOT ring ([Re | Im], without the last RZ layer, a phase
    that |.|^2 drops): the ring only permutes the probabilities."""
    n = _check(kind, inputs, weights)
    with torch.no_grad():
        if kind == "angle":
            x = fused._embed_angles(inputs, weights[0, :, 0])
        else:
            x = fused._apply_ry_layer(inputs, weights[0, :, 0], n)
        y = fused._evolve(x, weights, n)
        size = 2 ** n
        p = y[:, :size] ** 2 + y[:, size:] ** 2
        return p[:, fused.ring_permutation(n).to(p.device)]


def _diagonal_index(order: list[int], n: int) -> torch.Tensor:
    """Positions in the interleaved vec(rho) of the populations, in standard basis order (wire 0 most
    significant), for qubits stored in ``order`` (order[s] = the qubit at digit s)."""
    k = torch.arange(2 ** n)
    index = torch.zeros_like(k)
    for s, q in enumerate(order):
        index += 3 * ((k >> (n - 1 - q)) & 1) * 4 ** (n - 1 - s)
    return index


def _chunk(n: int, cdtype: torch.dtype) -> int:
    """Samples per density-matrix pass: about 2 MB per tensor, so that a pass stays in cache (measured on 2
    shared cores, n = 9, complex128: 26 ms per sample one at a time, 65 ms eight at a time, 143 ms at 16)."""
    item = 16 if cdtype == torch.complex128 else 8
    return max(1, (2 << 20) // (item * 4 ** n))


def _channels(model, n: int, cdtype: torch.dtype, device) -> _Channels:
    model = _local(model, n)
    key = (model, cdtype, str(device))
    ch = _CHANNELS.get(key)
    if ch is None:
        if len(_CHANNELS) > 32:
            _CHANNELS.clear()
        with torch.inference_mode(False):  # normal tensors even when first built under inference mode: the
            ch = _CHANNELS[key] = _Channels(model, cdtype, device)  # pull-back and training reuse them
    return ch


def _plan(kind: str, weights: torch.Tensor, model, n: int, real: torch.dtype, device) -> dict:
    """The input-independent part of the noisy circuit for these weights and this model: the ring's
    16 x 16 factors (single-qubit layers folded in), layer 1 of the angle head, the populations tail."""
    cdtype = torch.complex128 if real == torch.float64 else torch.complex64
    ch = _channels(model, n, cdtype, device)
    w = weights.to(real)
    n1 = ch.after_1q  # [n, 4, 4]: each wire's channels after a 1-qubit gate
    ry = n1 @ _ry_superop(w[:, :, 0], cdtype)  # [2, n, 4, 4]: RY and its channels, per layer and qubit
    rz = n1 @ _rz_superop(w[:, :, 1], cdtype)
    layer1 = rz[0] @ ry[0]  # [n, 4, 4]
    if kind == "amplitude" and ch.prep is not None:
        layer1 = layer1 @ ch.prep  # the preparation's channels before layer 1's gates
    eye = torch.eye(4, dtype=cdtype, device=device)
    g, g_tail = ch.cnot[0], ch.cnot[1]  # [n, 16, 16]: the first ring's CNOTs (full rho), the second's (populations)
    # the ring CNOT(q, q+1), CNOT(n-1, 0) with the single-qubit layers folded in (see the docstring)
    ring = []
    for q in range(n - 1):
        f = g[q]
        if kind == "amplitude":  # layer 1's RY RZ on qubit q+1 (and q = 0) before its first CNOT
            f = f @ (torch.kron(layer1[0], layer1[1]) if q == 0 else torch.kron(eye, layer1[q + 1]))
        if q >= 1:  # layer 2's RY on qubit q after its last CNOT
            f = torch.kron(ry[1, q], eye) @ f
        ring.append(f)
    ring.append(torch.kron(ry[1, n - 1], ry[1, 0]) @ g[n - 1])  # CNOT(n-1, 0), then layer 2's RY on both
    # the tail on populations: layer 2's RZ channels, the second ring with its channels
    t1 = [_population_transfer(n1[q], 1).to(real) for q in range(n)]  # RZ itself leaves populations as they are
    t2 = [_population_transfer(g_tail[q], 2).to(real) for q in range(n)]
    order_after = list(range(1, n)) + [0]
    return {"kind": kind, "n": n, "real": real, "cdtype": cdtype, "device": device, "ch": ch, "n1": n1,
            "layer1": layer1, "ring": ring, "t1": t1, "t2": t2, "diag": _diagonal_index(order_after, n).to(device)}


def _embedded(x: torch.Tensor, plan: dict) -> torch.Tensor:
    """The angle head's qubits after the embedding's RY and its channels (and the embedding's own
    channel): [b, n, 4] vec(rho_q), before layer 1."""
    cdtype, ch = plan["cdtype"], plan["ch"]
    e0 = torch.zeros(4, dtype=cdtype, device=plan["device"])
    e0[0] = 1
    emb = plan["n1"] @ _ry_superop(x.to(plan["real"]), cdtype)  # [b, n, 4, 4]: embedding RY and its channels
    if ch.prep is not None:
        emb = ch.prep @ emb
    return (emb @ e0[:, None])[..., 0]


def _embedding_plan(model, n: int, device) -> dict:
    """What :func:`_embedded` needs of a plan (the channels only), in float64: no weights, no ring."""
    ch = _channels(model, n, torch.complex128, device)
    return {"cdtype": torch.complex128, "real": torch.float64, "device": device, "ch": ch, "n1": ch.after_1q}


def _product(v: torch.Tensor) -> torch.Tensor:
    """n single-qubit vec(rho) [b, n, 4] -> their product state's vec(rho) [b, 4^n] (qubit 0 the first digit)."""
    rho = v[:, 0]
    for q in range(1, v.shape[1]):
        rho = (rho[:, :, None] * v[:, q, None, :]).reshape(v.shape[0], -1)
    return rho


def _interleaved(m: torch.Tensor, n: int) -> torch.Tensor:
    """Matrices [b, 2^n, 2^n] (rows x cols) -> vec [b, 4^n] in the interleaved layout (row bit, column bit)."""
    m = m.reshape(m.shape[0], *([2] * (2 * n)))
    return m.permute(0, *[a for q in range(n) for a in (1 + q, 1 + n + q)]).reshape(m.shape[0], 4 ** n)


def _start_to_z(rho: torch.Tensor, plan: dict, model) -> torch.Tensor:
    """vec(rho) [b, 4^n] where the pulled-back map starts (the angle head: before layer 1) -> the read-out <Z>
    [b, n]: layer 1 on a general state for the angle head (in the forward pass it acts on the product's
    factors), the ring, the populations tail, the readout confusion."""
    n = plan["n"]
    if plan["kind"] == "angle":
        for q in range(n):
            rho = _apply(rho, plan["layer1"][q], q, n, 1)
    p = readout_populations(_evolve_rho(rho, plan), model)
    return p @ _signs(n, p)


def _density_matrix_z(kind: str, inputs: torch.Tensor, weights: torch.Tensor, model) -> torch.Tensor:
    """Noisy <Z> [B, n] through every sample's density matrix (differentiable), then the readout confusion."""
    p = readout_populations(noisy_populations(kind, inputs, weights, model), model)
    return (p @ _signs(weights.shape[1], p)).to(inputs.dtype)


def _shot_estimate(populations: torch.Tensor, shots: int, generator, n: int) -> torch.Tensor:
    """<Z_q> [B, n] float64 as the mean of (-1)^bit_q over ``shots`` joint draws from measured populations."""
    counts = draw_counts(populations, shots, generator).to(torch.float64)
    return (counts @ _signs(n, counts)) / shots


class _one_thread:
    """torch on one thread inside (restored after): mid-sized ops stall on 2 busy cores with more."""

    def __enter__(self):
        self.threads = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.threads)


def _initial(x: torch.Tensor, plan: dict) -> torch.Tensor:
    """vec(rho) [b, 4^n] where the ring starts: the angle head's product state after layer 1's 1-qubit
    gates, the amplitude head's prepared state (its layer 1 is folded into the ring)."""
    if plan["kind"] == "angle":
        return _product((plan["layer1"] @ _embedded(x, plan)[..., None])[..., 0])  # layer 1 on each factor
    xs = x.to(plan["real"])
    return _interleaved(xs[:, :, None] * xs[:, None, :], plan["n"]).to(plan["cdtype"])


def _evolve_rho(rho: torch.Tensor, plan: dict) -> torch.Tensor:
    """vec(rho) [b, 4^n] at the ring's start -> the final populations [b, 2^n] (before readout)."""
    n, ring = plan["n"], plan["ring"]
    b = rho.shape[0]
    for q in range(n - 1):
        rho = _apply(rho, ring[q], q, n, 2)
    # wrap-around: move qubit 0's digit to the end, so (n-1, 0) are the last two digits
    rho = rho.reshape(b, 4, 4 ** (n - 1)).transpose(1, 2).reshape(b, 4 ** n)
    rho = _apply(rho, ring[n - 1], n - 2, n, 2)
    p = rho[:, plan["diag"]].real
    for q in range(n):
        p = _apply_populations(p, plan["t1"][q], (q,), n)
    for q in range(n):
        p = _apply_populations(p, plan["t2"][q], (q, (q + 1) % n), n)
    return p


def noisy_populations(kind: str, inputs: torch.Tensor, weights: torch.Tensor,
                      model: "NoiseModel | LocalNoiseModel") -> torch.Tensor:
    """The noisy final state's diagonal [B, 2^n] (before readout), from the density matrix; differentiable."""
    n = _check(kind, inputs, weights)
    real = inputs.dtype if inputs.dtype in (torch.float32, torch.float64) else torch.float64
    plan = _plan(kind, weights, model, n, real, inputs.device)
    outs = []
    chunk = _chunk(n, plan["cdtype"])
    for start in range(0, inputs.shape[0], chunk):
        outs.append(_evolve_rho(_initial(inputs[start:start + chunk], plan), plan))
    if not outs:
        return torch.zeros(0, 2 ** n, dtype=real, device=inputs.device)
    return torch.cat(outs)


# ------------------------------------------------- exact noisy <Z> at inference: the Heisenberg picture

_OBSERVABLES: dict = {}  # (kind, weights bytes, model, n, device) -> the <Z> observables where the ring starts (4 kept)


def _observables(kind: str, weights: torch.Tensor, model, n: int, device) -> torch.Tensor:
    """The noisy circuit's <Z_q>, read out through the confusion, as linear functionals of vec(rho) where the
    ring starts (the angle head: before layer 1): [n, 4^n] float64. The map from there to the read-out <Z>
    does not depend on the input, so it is computed once per (weights, model), by differentiating it
    (linear: its gradient is itself) at a real vec(rho), which the heads' starting states are; then every
    frame costs a contraction instead of a density-matrix simulation."""
    w = weights.detach().to(torch.float64).cpu()
    key = (kind, w.numpy().tobytes(), model, n, str(device))
    found = _OBSERVABLES.get(key)
    if found is not None:
        return found
    with _one_thread():  # 0.9 s; 11.6 s measured for the amplitude head on 2 threads of 2 busy cores
        found = _pull_back(kind, w.to(device), model, n, device)
    if len(_OBSERVABLES) >= 4:  # an amplitude entry is 19 MB
        _OBSERVABLES.clear()
    _OBSERVABLES[key] = found
    return found


def _pull_back(kind: str, w: torch.Tensor, model, n: int, device) -> torch.Tensor:
    with torch.enable_grad():
        plan = _plan(kind, w, model, n, torch.float64, device)
        start = torch.zeros(1, 4 ** n, dtype=torch.float64, device=device, requires_grad=True)
        z = _start_to_z(start.to(plan["cdtype"]), plan, model)
        rows = [torch.autograd.grad(z[0, q], start, retain_graph=q < n - 1)[0][0] for q in range(n)]
    found = torch.stack(rows)
    if kind == "amplitude":  # as a quadratic form on the amplitudes: [n, 2^n, 2^n], rows x cols, symmetrised
        m = found.reshape(n, *([2] * (2 * n))).permute(0, *range(1, 2 * n, 2), *range(2, 2 * n + 1, 2))
        m = m.reshape(n, 2 ** n, 2 ** n)
        found = (m + m.transpose(1, 2)) / 2
    return found


def heisenberg_expectations(kind: str, inputs: torch.Tensor, weights: torch.Tensor,
                            model: "NoiseModel | LocalNoiseModel") -> torch.Tensor:
    """Exact noisy <Z> [B, n] after the readout confusion, the same numbers as the density matrix (to ~1e-15
    in float64), without one per frame: the amplitude head's <Z_q> is x^T M_q x, the angle head's the
    contraction of its observable with the n single-qubit states of the embedding. No gradient (inference)."""
    n = _check(kind, inputs, weights)
    if inputs.shape[0] == 0:
        return torch.zeros(0, n, dtype=inputs.dtype, device=inputs.device)
    if torch.is_inference_mode_enabled():  # autograd (the pull-back) cannot run there: the density matrix
        return _density_matrix_z(kind, inputs, weights, model)
    with torch.no_grad():
        obs = _observables(kind, weights, model, n, inputs.device)
        x = inputs.detach().to(torch.float64)
        if kind == "amplitude":
            return ((x @ obs) * x).sum(-1).transpose(0, 1).to(inputs.dtype)  # [n, B, 2^n] -> [B, n]
        embed = _embedding_plan(model, n, inputs.device)
        outs = []
        for start in range(0, x.shape[0], HEISENBERG_CHUNK):  # [chunk, 4^n] product states, ~34 MB at a time
            # vec(rho) of each qubit after the embedding is real: RY and every channel allowed there (depolarising,
            # amplitude and phase damping) are real in this basis (the per-wire tests with preparation channels);
            # the product state, then one matrix product (7x faster here than contracting digit by digit)
            outs.append(_product(_embedded(x[start:start + HEISENBERG_CHUNK], embed).real) @ obs.transpose(0, 1))
    return torch.cat(outs).to(inputs.dtype)


#: Samples per pass of the angle head's shortcut (its product states are 4^8 float64 each)
HEISENBERG_CHUNK = 64


@functools.lru_cache(maxsize=64)
def _local(model, n: int) -> "LocalNoiseModel":
    """Either model type as a LocalNoiseModel on n wires (cached: building one checks every strength)."""
    if isinstance(model, NoiseModel):
        return model.local(n)
    if model.n_qubits != n:
        raise ValueError(f"the noise model has {model.n_qubits} wires, the circuit {n}")
    return model


def readout_populations(p: torch.Tensor, model: "NoiseModel | LocalNoiseModel") -> torch.Tensor:
    """The readout confusion on every qubit of populations p [B, 2^n] (each wire its own, for a LocalNoiseModel)."""
    n = p.shape[1].bit_length() - 1
    for q, (p01, p10) in enumerate(_readout_pairs(model, n)):
        if (p01, p10) != (0.0, 0.0):
            m = torch.tensor([[1 - p01, p10], [p01, 1 - p10]], dtype=p.dtype, device=p.device)
            p = _apply_populations(p, m, (q,), n)
    return p


def readout_expectations(z: torch.Tensor, model: "NoiseModel | LocalNoiseModel") -> torch.Tensor:
    """<Z> read through the confusion: (1 - p01 - p10) <Z> + (p10 - p01), per qubit."""
    if isinstance(model, NoiseModel):
        p01, p10 = model.readout
        if (p01, p10) == (0.0, 0.0):
            return z
        return (1 - p01 - p10) * z + (p10 - p01)
    pairs = torch.tensor(_readout_pairs(model, z.shape[-1]), dtype=z.dtype, device=z.device)
    if not bool(pairs.any()):
        return z
    return (1 - pairs[:, 0] - pairs[:, 1]) * z + (pairs[:, 1] - pairs[:, 0])


def _signs(n: int, like: torch.Tensor) -> torch.Tensor:
    """(-1)^bit [2^n, n], a copy: fused's cached table may have been made under inference mode, and autograd
    cannot save such a tensor for backward."""
    return fused.z_signs(n).to(dtype=like.dtype, device=like.device, copy=True)


def _generator(generator: torch.Generator | None, seed: int | None, device) -> torch.Generator | None:
    if generator is not None and seed is not None:
        raise ValueError("pass a generator or a seed, not both")
    if seed is not None:
        return torch.Generator(device=device).manual_seed(int(seed))
    return generator


def _shots(shots) -> int:
    if isinstance(shots, bool) or not isinstance(shots, numbers.Integral) or shots < 1:
        raise ValueError(f"shots must be a positive integer or None, got {shots!r}")
    return int(shots)


def _numpy_rng(generator: torch.Generator | None) -> np.random.Generator:
    """A numpy generator seeded from the torch one (which moves on), or from torch's global generator."""
    device = generator.device if generator is not None else "cpu"
    return np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,), generator=generator, device=device)))


def draw_counts(populations: torch.Tensor, shots: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """[B, 2^n] populations -> [B, 2^n] int64 counts of ``shots`` independent joint draws per row: one
    Multinomial(shots, p) per row (numpy's ``Generator.multinomial``, seeded from ``generator``; exact,
    and 1.5-3x faster here than drawing the shots one by one with torch.searchsorted)."""
    shots = _shots(shots)
    b, size = populations.shape
    if b == 0:
        return torch.zeros(0, size, dtype=torch.long, device=populations.device)
    p = populations.detach().to(torch.float64).cpu()
    if bool((p < 0).any()):  # rounding in a density matrix's diagonal (-1e-17): those states are empty
        p = p.clamp_min(0)
    total = p.sum(dim=1, keepdim=True)
    if not bool((total > 0).all()) or not bool(torch.isfinite(total).all()):
        raise ValueError("populations must be finite with a positive sum in every row")
    counts = _numpy_rng(generator).multinomial(shots, (p / total).numpy())
    return torch.from_numpy(counts).to(populations.device)


def draw(populations: torch.Tensor, shots: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """[B, 2^n] populations -> [B, shots] basis-state indices, shot by shot: the counts of
    :func:`draw_counts` in a uniformly random order (the same distribution as ``shots`` independent draws)."""
    counts = draw_counts(populations, shots, generator)
    b, size = counts.shape
    states = torch.arange(size, device=counts.device).repeat(b)
    index = torch.repeat_interleave(states, counts.reshape(-1)).reshape(b, -1)  # each row sorted
    order = torch.rand(b, index.shape[1], generator=generator, device=counts.device).argsort(dim=1)
    return torch.gather(index, 1, order)


def bits_of(index: torch.Tensor, n: int) -> torch.Tensor:
    """Basis-state indices [...] -> [..., n] uint8 bits, column q = wire q (wire 0 the most significant)."""
    shift = torch.arange(n - 1, -1, -1, device=index.device)
    return ((index[..., None] >> shift) & 1).to(torch.uint8)


def measured_populations(kind: str, inputs: torch.Tensor, weights: torch.Tensor,
                         noise: NoiseModel | None = None) -> torch.Tensor:
    """[B, 2^n] the distribution of measured bitstrings: the final state's diagonal (noisy or not), then the
    readout confusion. Drawing from it is the same, in distribution, as drawing the prepared bitstring and
    flipping each of its bits per shot (0 -> 1 with p01, 1 -> 0 with p10), independently."""
    noise = noise or NoiseModel()
    with torch.no_grad():
        p = noisy_populations(kind, inputs, weights, noise) if noise.gate_noise else probabilities(kind, inputs, weights)
        return readout_populations(p.to(torch.float64), noise)


def sample(kind: str, inputs: torch.Tensor, weights: torch.Tensor, shots: int, noise: NoiseModel | None = None,
           generator: torch.Generator | None = None, seed: int | None = None) -> torch.Tensor:
    """[B, shots, n] uint8 measured bitstrings (all qubits measured together, shot by shot in draw order)."""
    n = _check(kind, inputs, weights)
    shots = _shots(shots)
    g = _generator(generator, seed, inputs.device)
    return bits_of(draw(measured_populations(kind, inputs, weights, noise), shots, g), n)


def expectations(kind: str, inputs: torch.Tensor, weights: torch.Tensor, shots: int | None = None,
                 noise: NoiseModel | None = None, generator: torch.Generator | None = None,
                 seed: int | None = None) -> torch.Tensor:
    """<Z_q> [B, n] of the ``kind`` circuit for circuit inputs [B, .] (as VQCHead.circuit_inputs gives)
    and weights [2, n, 2]: exact (``shots=None``) or estimated from ``shots`` joint samples; noiseless
    (``noise`` None or all zero: the existing fused path) or with ``noise``'s channels (module docstring).
    Shot estimates are seeded by ``generator`` or ``seed`` and carry no gradient; the exact noisy path is
    differentiable."""
    n = _check(kind, inputs, weights)
    if noise is not None and not isinstance(noise, (NoiseModel, LocalNoiseModel)):
        raise ValueError(f"noise must be a NoiseModel, a LocalNoiseModel or None, got {type(noise).__name__}")
    noise = noise or NoiseModel()
    if shots is None:
        if noise.is_zero:
            return exact(kind, inputs, weights)
        if not noise.gate_noise:
            return readout_expectations(exact(kind, inputs, weights), noise)
        if not torch.is_grad_enabled() or not (inputs.requires_grad or weights.requires_grad):
            return heisenberg_expectations(kind, inputs, weights, noise)
        return _density_matrix_z(kind, inputs, weights, noise)
    shots = _shots(shots)
    g = _generator(generator, seed, inputs.device)
    # mean of (-1)^bit_q over the shots = sum over basis states of count * z_q / shots
    return _shot_estimate(measured_populations(kind, inputs, weights, noise), shots, g, n).to(inputs.dtype)


# ----------------------------------------------------------------------------- training through the read-out

def _aggregate(kind: str, x: torch.Tensor, g: torch.Tensor, plan: dict, chunk: int = 32) -> torch.Tensor:
    """sum_b g[b, q] vec(rho_b) [n, 4^n] (complex), rho_b the starting state of sample b where the pulled-back
    map starts (amplitude: x_b x_b^T; angle: the embedding's product state, before layer 1)."""
    n = plan["n"]
    if kind == "amplitude":
        return _interleaved(torch.stack([(x * g[:, q:q + 1]).transpose(0, 1) @ x for q in range(n)]), n).to(plan["cdtype"])
    out = torch.zeros(n, 4 ** n, dtype=torch.float64, device=x.device)
    for start in range(0, x.shape[0], chunk):
        out += g[start:start + chunk].transpose(0, 1) @ _product(_embedded(x[start:start + chunk], plan).real)
    return out.to(plan["cdtype"])


class _NoisyZ(torch.autograd.Function):
    """Noisy <Z> [B, n] with the gradient of the exact noisy <Z> (the straight-through rule under shots).

    Forward: the shot estimate when ``shots`` is set (the density matrix's diagonal, then joint shots), else the
    exact noisy <Z> (the Heisenberg shortcut). Backward: for the weights, the pulled-back map is linear in the
    starting state, so sum_b g_bq d<Z_bq>/dtheta is the gradient of sum_q <Z_q> of ONE state per qubit,
    sum_b g_bq rho_b, through the density matrix: n simulations per batch, not B. For the inputs: the gradient
    of the shortcut's contraction with the observables held fixed (x^T M x, or the embedding's product)."""

    @staticmethod
    def forward(ctx, inputs, weights, kind, model, shots, generator):
        ctx.kind, ctx.model = kind, model
        ctx.save_for_backward(inputs, weights)
        if shots is None:
            return heisenberg_expectations(kind, inputs, weights, model)
        return _shot_estimate(measured_populations(kind, inputs, weights, model), shots, generator,
                              weights.shape[1]).to(inputs.dtype)

    @staticmethod
    def backward(ctx, grad):
        inputs, weights = ctx.saved_tensors
        kind, model = ctx.kind, ctx.model
        n = weights.shape[1]
        g = grad.detach().to(torch.float64)
        x = inputs.detach().to(torch.float64)
        grad_x = grad_w = None
        with _one_thread(), torch.enable_grad():  # one thread, as the pull-back
            if ctx.needs_input_grad[1]:
                w = weights.detach().to(torch.float64).requires_grad_(True)
                plan = _plan(kind, w, model, n, torch.float64, inputs.device)
                with torch.no_grad():
                    rho_bar = _aggregate(kind, x, g, plan)
                total = torch.zeros((), dtype=torch.float64, device=inputs.device)
                for q in range(n):  # one state at a time: the graph of one 4^n density matrix in memory
                    total = total + _start_to_z(rho_bar[q:q + 1], plan, model)[0, q]
                grad_w = torch.autograd.grad(total, w)[0].to(weights.dtype)
            if ctx.needs_input_grad[0]:
                obs = _observables(kind, weights, model, n, inputs.device)
                if kind == "amplitude":
                    grad_x = 2 * sum((x @ obs[q]) * g[:, q:q + 1] for q in range(n))
                else:
                    xg = x.clone().requires_grad_(True)
                    rho = _product(_embedded(xg, _embedding_plan(model, n, inputs.device)).real)
                    grad_x = torch.autograd.grad(rho @ obs.transpose(0, 1), xg, g)[0]
                grad_x = grad_x.to(inputs.dtype)
        return grad_x, grad_w, None, None, None, None


def train_expectations(kind: str, inputs: torch.Tensor, weights: torch.Tensor, shots: int | None = None,
                       noise: "NoiseModel | LocalNoiseModel | None" = None,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """<Z> [B, n] as :func:`expectations` reads it out (the same forward values), with a gradient also under
    shots: the gradient of the exact (noisy) <Z>, which the shot estimate is an unbiased estimate of (the
    straight-through rule; parameter-shift on hardware would estimate that same gradient from shots, at two
    circuits per parameter). What noise-aware distillation trains through; the exact noisy gradient costs n
    density-matrix simulations per batch (:class:`_NoisyZ`), not one per sample."""
    n = _check(kind, inputs, weights)
    noise = noise or NoiseModel()
    if noise.gate_noise:
        return _NoisyZ.apply(inputs, weights, kind, noise, None if shots is None else _shots(shots), generator)
    z = readout_expectations(exact(kind, inputs, weights), noise)  # differentiable (the fused path)
    if shots is None:
        return z
    est = _shot_estimate(measured_populations(kind, inputs, weights, noise), _shots(shots), generator, n).to(z.dtype)
    return est + (z - z.detach())


# ----------------------------------------------------------------------------- PennyLane's side

def reference_operations(circuit, inputs, weights, model: NoiseModel | None = None) -> list:
    """The operations of ``circuit`` (a PennyLane quantum function of (inputs, weights): pass
    ``vkd_policy.heads.circuit(kind, n_qubits)``, the heads' one definition) for one sample, the angle
    embedding as its RY gates, with the rule's channels inserted after every gate (PennyLane's own
    channels; zero-strength ones left out, which is the same map) and the readout channel on every wire
    at the end. (The circuit comes in as an argument: vkd_policy.heads imports this module.)"""
    import pennylane as qml

    model = model or NoiseModel()
    n = weights.shape[1]
    with qml.queuing.AnnotatedQueue() as queue:
        circuit(inputs, weights)
    tape = qml.tape.QuantumScript.from_queue(queue)
    ops = []
    for op in tape.operations:
        ops.extend(op.decomposition() if op.name == "AngleEmbedding" else [op])
    depol2 = [k.numpy() for k in depolarizing_2q_kraus(model.depolarizing_2q)] if model.depolarizing_2q else None
    out = []

    def damp(wire):
        if model.amplitude_damping:
            out.append(qml.AmplitudeDamping(model.amplitude_damping, wires=wire))
        if model.phase_damping:
            out.append(qml.PhaseDamping(model.phase_damping, wires=wire))

    for op in ops:
        out.append(op)
        if op.name in ("AmplitudeEmbedding", "StatePrep"):
            continue  # the state preparation is ideal
        wires = list(op.wires)
        if len(wires) == 1:
            if model.depolarizing_1q:
                out.append(qml.DepolarizingChannel(model.depolarizing_1q, wires=wires[0]))
            damp(wires[0])
        elif len(wires) == 2:
            if depol2 is not None:
                out.append(qml.QubitChannel(depol2, wires=wires))
            damp(wires[0])
            damp(wires[1])
        else:
            raise AssertionError(f"unexpected {len(wires)}-qubit gate {op.name}")
    if model.readout != (0.0, 0.0):
        kraus = [k.numpy() for k in readout_kraus(*model.readout)]
        out.extend(qml.QubitChannel(kraus, wires=q) for q in range(n))
    return out


def reference_expectations(circuit, inputs, weights, model: NoiseModel | None = None,
                           readout_prob: float | None = None) -> list[float]:
    """<Z_q> of one sample on PennyLane ``default.mixed`` with the rule's channels (float64);
    ``readout_prob``: default.mixed's own (symmetric) readout error on top."""
    import pennylane as qml

    n = weights.shape[1]
    tape = qml.tape.QuantumScript(reference_operations(circuit, inputs, weights, model),
                                  [qml.expval(qml.PauliZ(q)) for q in range(n)])
    device = qml.device("default.mixed", wires=n, readout_prob=readout_prob)
    if readout_prob is not None:
        # PennyLane 0.45.1 hands the float itself to measure(), which iterates it (TypeError; PennyLane
        # issue #9612): give it the list of channels it expects, its bit flip at measurement
        device.readout_err = [lambda wire: qml.BitFlip(readout_prob, wires=wire)]
    (result,) = qml.execute([tape], device)
    return [float(v) for v in result]


def reference_samples(circuit, inputs, weights, shots: int, seed: int):
    """[shots, n] bitstrings of one sample from PennyLane ``default.qubit`` with ``shots`` (qml.sample
    of all wires: joint samples) for the noiseless circuit."""
    import pennylane as qml

    n = weights.shape[1]
    tape = qml.tape.QuantumScript(reference_operations(circuit, inputs, weights), [qml.sample(wires=range(n))],
                                  shots=shots)
    (result,) = qml.execute([tape], qml.device("default.qubit", wires=n, seed=seed))
    return result


def reference_probabilities(circuit, inputs, weights):
    """[2^n] exact probabilities (qml.probs of all wires) of the noiseless circuit on ``default.qubit``."""
    import pennylane as qml

    n = weights.shape[1]
    tape = qml.tape.QuantumScript(reference_operations(circuit, inputs, weights), [qml.probs(wires=range(n))])
    (result,) = qml.execute([tape], qml.device("default.qubit", wires=n))
    return result
