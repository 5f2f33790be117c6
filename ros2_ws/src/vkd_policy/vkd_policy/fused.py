"""``fused``: vkd's own batched, differentiable torch simulation of the heads' circuits.

The circuit (one definition, :func:`vkd_policy.circuits.circuit`):
embedding (angle: RY(theta_q) on every qubit; amplitude: the normalised 2^n vector), then
2 layers of [RY(w[l,q,0]) then RZ(w[l,q,1]) on every qubit, CNOT(q, q+1 mod n) for q = 0..n-1],
then <Z_q> on every qubit. Wire 0 is the most significant bit of a basis index (PennyLane's order).

How it is fast:

* the state of the whole batch is one tensor [B, 2^n]; each single-qubit gate is a 2x2 contraction
  on one axis, each layer's CNOT ring is one fixed permutation of basis indices (an index gather);
* the angle embedding and the first layer's rotations act on a product state, so they are applied
  to each qubit's 2-vector before the product is formed;
* <Z_q> is |psi|^2 times a fixed [2^n, n] sign matrix.

Everything is plain torch autograd, so outputs and gradients equal PennyLane's to float precision
(tests compare with ``lightning.qubit`` in float64).
"""
from __future__ import annotations

from functools import lru_cache

import torch

LAYERS = 2


@lru_cache(maxsize=None)
def ring_permutation(n: int) -> torch.Tensor:
    """Index array p with (ring psi)[k] = psi[p[k]] for CNOT(0,1), CNOT(1,2), ..., CNOT(n-1,0)."""
    idx = torch.arange(2 ** n)
    bits = [(idx >> (n - 1 - q)) & 1 for q in range(n)]  # bit of wire q (wire 0 = MSB)
    # apply the CNOTs to basis labels in circuit order: |k> -> |f(k)>, so psi'[f(k)] = psi[k]
    for q in range(n):
        c, t = q, (q + 1) % n
        bits[t] = bits[t] ^ bits[c]
    image = sum(b << (n - 1 - q) for q, b in enumerate(bits))
    perm = torch.empty_like(idx)
    perm[image] = idx
    return perm


@lru_cache(maxsize=None)
def z_signs(n: int, dtype: torch.dtype) -> torch.Tensor:
    idx = torch.arange(2 ** n)
    return torch.stack([1 - 2 * ((idx >> (n - 1 - q)) & 1) for q in range(n)], dim=1).to(dtype)


def rot(weights_lq: torch.Tensor, cdtype: torch.dtype) -> torch.Tensor:
    """RZ(b) @ RY(a) for every (a, b) pair in [..., 2] -> complex [..., 2, 2]."""
    a, b = weights_lq[..., 0], weights_lq[..., 1]
    ca, sa = torch.cos(a / 2), torch.sin(a / 2)
    ez = torch.polar(torch.ones_like(b), -b / 2)  # e^{-ib/2}
    ezc = ez.conj()
    row0 = torch.stack([ez * ca, -ez * sa], dim=-1)
    row1 = torch.stack([ezc * sa, ezc * ca], dim=-1)
    return torch.stack([row0, row1], dim=-2).to(cdtype)


def _apply_1q(psi: torch.Tensor, gate: torch.Tensor, q: int, n: int) -> torch.Tensor:
    B = psi.shape[0]
    view = psi.reshape(B, 2 ** q, 2, 2 ** (n - q - 1))
    return torch.einsum("ij,bljr->blir", gate, view).reshape(B, 2 ** n)


def _variational(psi: torch.Tensor, weights: torch.Tensor, n: int, start_layer: int) -> torch.Tensor:
    perm = ring_permutation(n).to(psi.device)
    for layer in range(start_layer, LAYERS):
        gates = rot(weights[layer], psi.dtype)
        for q in range(n):
            psi = _apply_1q(psi, gates[q], q, n)
        psi = psi.index_select(1, perm)
    return psi


def _expect_z(psi: torch.Tensor, n: int) -> torch.Tensor:
    probs = psi.real ** 2 + psi.imag ** 2
    return probs @ z_signs(n, probs.dtype).to(probs.device)


def complex_of(dtype: torch.dtype) -> torch.dtype:
    return torch.complex128 if dtype == torch.float64 else torch.complex64


def angle_circuit(angles: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the angle circuit for angles [B, n] and weights [2, n, 2] -> [B, n]."""
    B, n = angles.shape
    cdtype = complex_of(angles.dtype)
    # |0> -RY(theta)-> [cos, sin]; then layer 0's RZ.RY acts on each qubit before the product
    v = torch.stack([torch.cos(angles / 2), torch.sin(angles / 2)], dim=-1).to(cdtype)  # [B, n, 2]
    v = torch.einsum("qij,bqj->bqi", rot(weights[0], cdtype), v)
    psi = v[:, 0]
    for q in range(1, n):
        psi = (psi[:, :, None] * v[:, q, None, :]).reshape(B, -1)
    psi = psi.index_select(1, ring_permutation(n).to(psi.device))
    return _expect_z(_variational(psi, weights, n, start_layer=1), n)


def amplitude_circuit(state: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the amplitude circuit for normalised real states [B, 2^n] -> [B, n]."""
    n = int(round(torch.log2(torch.tensor(float(state.shape[1]))).item()))
    psi = state.to(complex_of(state.dtype))
    return _expect_z(_variational(psi, weights, n, start_layer=0), n)
