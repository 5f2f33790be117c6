"""``fused``: vkd's own batched, differentiable torch simulation of the heads' circuits.

The circuit (one definition, :func:`vkd_policy.heads.circuit`): embedding (angle: RY(theta_q) on
every qubit; amplitude: the normalised real 2^n vector), then 2 layers of [RY(w[l,q,0]) then
RZ(w[l,q,1]) on every qubit, then CNOT(q, q+1 mod n) for q = 0..n-1], then <Z_q> on every qubit.
Wire 0 is the most significant bit of a basis index (PennyLane's order).

The variational block is compiled once per call (per optimiser step) from the weights into a few
small factors, then applied to the whole batch; identities of this circuit make most of it real:

* a layer's RY gates form one real Kronecker product K = K_hi (x) K_lo over the high and low half of
  the wires, applied to the batch viewed as [B, 2^h, 2^l] as two small matrix products
  (K_hi @ psi @ K_lo^T) instead of 2^n x 2^n work;
* a layer's RZ gates form one diagonal phase e^{i phi(k)}, phi = -1/2 sum_q w_q z_q(k);
* the CNOT ring is a permutation of basis indices (a gather); the last one is folded into the
  signs of the <Z> read-out (|P psi|^2 = P |psi|^2);
* the second layer's RZ phase sits between the last RY and the final permutation + |.|^2, so it
  cancels: <Z_q> does not depend on w[1, :, 1] (PennyLane agrees: those gradients are exactly 0);
* angle embedding: RY(theta) then RY(a) on |0> is RY(theta + a) on |0>, so the first layer's RY
  joins the embedding and the first state is a real product state.

So the only complex step is one elementwise phase; the rest is real batched matrix products.

Two implementations of exactly this: for CPU tensors in float32/float64, C kernels with an adjoint
backward (:mod:`vkd_policy.circuit_c`: the batch in tiles, each state in cache; the circuit's
forward + backward 5-8x faster than the torch ops here, a head's training step 2.5-3x); otherwise
(GPU, other dtypes, no C compiler, ``VKD_FUSED=torch``) the torch autograd code below.
Outputs and gradients of both equal PennyLane's to float precision (tests compare them with each
other, with ``lightning.qubit`` in float64 and with ``default.qubit``).
"""
from __future__ import annotations

from functools import lru_cache

import torch

from vkd_policy import circuit_c

LAYERS = 2

# Saturated angles make amplitudes like cos(pi/2)^k: products underflow into subnormal floats,
# which x86 handles ~100x slower (measured: 390 ms instead of 4 ms per training step on real
# teacher features). Flushing them to zero changes nothing above 1e-38 and keeps steps fast.
torch.set_flush_denormal(True)


@lru_cache(maxsize=None)
def _ring(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(perm, image) of the CNOT ring CNOT(0,1), ..., CNOT(n-1,0) on basis labels:
    |k> -> |image[k]>, and (ring psi)[j] = psi[perm[j]]."""
    idx = torch.arange(2 ** n)
    bits = [(idx >> (n - 1 - q)) & 1 for q in range(n)]
    for q in range(n):
        bits[(q + 1) % n] = bits[(q + 1) % n] ^ bits[q]
    image = sum(b << (n - 1 - q) for q, b in enumerate(bits))
    perm = torch.empty_like(idx)
    perm[image] = idx
    return perm, image


def ring_permutation(n: int) -> torch.Tensor:
    return _ring(n)[0]


@lru_cache(maxsize=None)
def z_signs(n: int) -> torch.Tensor:
    """[2^n, n] float64: z_q(k) = +1 if wire q of basis state k is 0, else -1."""
    idx = torch.arange(2 ** n)
    return torch.stack([1 - 2 * ((idx >> (n - 1 - q)) & 1) for q in range(n)], dim=1).double()


@lru_cache(maxsize=None)
def _readout_signs(n: int) -> torch.Tensor:
    """Signs with the final CNOT ring folded in: <Z_q> = sum_k |psi_k|^2 z_q(image[k])."""
    return z_signs(n)[_ring(n)[1]]


_CONSTANTS: dict = {}


def _cached(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A constant table in ``like``'s dtype and device, converted once."""
    key = (id(t), like.dtype, like.device)
    if key not in _CONSTANTS:
        _CONSTANTS[key] = (t, t.to(dtype=like.dtype, device=like.device))  # keep t alive with its id
    return _CONSTANTS[key][1]


@lru_cache(maxsize=None)
def _bits(m: int) -> torch.Tensor:
    """[m, 2^m] long: bit of wire q (first wire most significant) in each index."""
    idx = torch.arange(2 ** m)
    return torch.stack([(idx >> (m - 1 - q)) & 1 for q in range(m)])


def _product(v: torch.Tensor) -> torch.Tensor:
    """Kronecker product over axis -2 of 2-vectors v [..., m, 2] -> [..., 2^m] (one gather, one prod)."""
    m = v.shape[-2]
    bits = _bits(m).to(v.device)
    picked = torch.gather(v, -1, bits.expand(*v.shape[:-2], m, 2 ** m))
    return picked.prod(dim=-2)


def _kron_ry(angles: torch.Tensor) -> torch.Tensor:
    """Kronecker product of RY(angles[q]) over the given wires (first wire most significant):
    K[i, j] = prod_q RY_q[bit_q(i), bit_q(j)], one gather and one product."""
    m = angles.shape[0]
    c, s = torch.cos(angles / 2), torch.sin(angles / 2)
    flat = torch.stack([c, -s, s, c], dim=-1)  # RY entries (00, 01, 10, 11) per wire: [m, 4]
    bits = _bits(m).to(angles.device)
    pair = (2 * bits[:, :, None] + bits[:, None, :]).reshape(m, -1)  # [m, 4^m] entry index per wire
    return torch.gather(flat, 1, pair).prod(dim=0).reshape(2 ** m, 2 ** m)


def _apply_ry_layer(x: torch.Tensor, angles: torch.Tensor, n: int) -> torch.Tensor:
    """RY(angles[q]) on every wire of real states x [M, 2^n], as K_hi @ X @ K_lo^T."""
    h = n // 2 + n % 2
    k_hi, k_lo = _kron_ry(angles[:h]), _kron_ry(angles[h:])
    view = x.reshape(-1, 2 ** h, 2 ** (n - h))
    # low wires first: [M*2^h, 2^l] @ K_lo^T is one plain product, no transposed copies (~30 % faster)
    return torch.matmul(k_hi, torch.matmul(view, k_lo.transpose(0, 1))).reshape(x.shape)


@lru_cache(maxsize=None)
def _ring_z_signs(n: int) -> torch.Tensor:
    """z_signs with rows in ring order: the phase of basis state perm[j], for the state after the ring."""
    return z_signs(n)[_ring(n)[0]]


@lru_cache(maxsize=None)
def _doubled_readout_signs(n: int) -> torch.Tensor:
    """[2^(n+1), n]: the read-out signs for [Re | Im] side by side (|psi|^2 = Re^2 + Im^2)."""
    signs = _readout_signs(n)
    return torch.cat([signs, signs], dim=0)


def _evolve(x: torch.Tensor, weights: torch.Tensor, n: int) -> torch.Tensor:
    """First layer's RZ, the CNOT ring, the second layer's RY (its RZ cancels), on real states
    x [B, 2^n] -> [Re | Im] [B, 2^(n+1)] of the state before the read-out.

    The ring is a permutation P and the RZ layer a diagonal phase D: P D x = D' (P x) with D'
    the phases read in ring order, so the permutation acts on the real x and the phase makes
    Re and Im in one broadcast product, stacked for one pass of the RY layer."""
    B, N = x.shape
    phi = -0.5 * (_cached(_ring_z_signs(n), x) @ weights[0, :, 1])  # [N], in ring order
    trig = torch.stack([torch.cos(phi), torch.sin(phi)])  # [2, N]
    y = x.index_select(1, _ring(n)[0].to(x.device))[:, None, :] * trig  # [B, 2, N]
    return _apply_ry_layer(y.reshape(2 * B, N), weights[1, :, 0], n).reshape(B, 2 * N)


def _readout(y: torch.Tensor, n: int) -> torch.Tensor:
    """<Z_q> from [Re | Im] [B, 2^(n+1)], the final CNOT ring folded into the signs."""
    return (y * y) @ _cached(_doubled_readout_signs(n), y)


def _embed_angles(angles: torch.Tensor, first_ry: torch.Tensor) -> torch.Tensor:
    """The real product state RY(theta + a)|0...0> [B, 2^n] (the first layer's RY joins the embedding)."""
    B, n = angles.shape
    half = (angles + first_ry) / 2
    v = torch.stack([torch.cos(half), torch.sin(half)], dim=-1)
    h = n // 2
    return (_product(v[:, :h])[:, :, None] * _product(v[:, h:])[:, None, :]).reshape(B, 2 ** n)  # (B may be 0)


def angle_circuit_torch(angles: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the angle circuit for angles [B, n] and weights [2, n, 2] -> [B, n] (torch ops)."""
    n = angles.shape[1]
    x = _embed_angles(angles, weights[0, :, 0])  # RY(a) RY(theta) |0> = RY(theta + a) |0>
    return _readout(_evolve(x, weights, n), n)


def amplitude_circuit_torch(state: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the amplitude circuit for normalised real states [B, 2^n] -> [B, n] (torch ops)."""
    n = state.shape[1].bit_length() - 1
    x = _apply_ry_layer(state, weights[0, :, 0], n)
    return _readout(_evolve(x, weights, n), n)


def angle_circuit(angles: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the angle circuit: the C kernels (:mod:`vkd_policy.circuit_c`) for CPU float32/64, else torch.
    angles [B, n], weights [2, n, 2] of the same dtype and device (else a ValueError saying what differs)."""
    circuit_c.check_arguments("angle", angles, weights)
    if circuit_c.usable(angles, weights):
        return circuit_c.circuit("angle", angles, weights)
    return angle_circuit_torch(angles, weights)


def amplitude_circuit(state: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> of the amplitude circuit: the C kernels for CPU float32/64, else torch. state [B, 2^n],
    weights [2, n, 2] of the same dtype and device (else a ValueError saying what differs)."""
    circuit_c.check_arguments("amplitude", state, weights)
    if circuit_c.usable(state, weights):
        return circuit_c.circuit("amplitude", state, weights)
    return amplitude_circuit_torch(state, weights)


# ----------------------------------------------------------------------------- inference
# Without gradients, the whole input-independent part of a circuit is one fixed linear map W of
# the embedded real state x (angle: after the embedding + first RY; amplitude: the state itself):
# final state = x @ W, W = [Re | Im] of shape [2^n, 2^(n+1)], built by sending the basis states
# through the same code as training. Then <Z> = |x @ W|^2 @ signs: three ops per batch instead of
# ~30. W is cached per weights version (an optimiser step or load_state_dict bumps it).

_COMPILED: dict = {}


def compiled_map(kind: str, weights: torch.Tensor) -> torch.Tensor:
    """W for ``kind`` (angle|amplitude) and these weights, cached until the weights change."""
    key = (kind, weights.data_ptr(), weights._version, weights.dtype, weights.device, tuple(weights.shape))
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit[1]
    n = weights.shape[1]
    with torch.no_grad():
        basis = torch.eye(2 ** n, dtype=weights.dtype, device=weights.device)
        x = basis if kind == "angle" else _apply_ry_layer(basis, weights[0, :, 0], n)
        w = _evolve(x, weights, n).contiguous()
    if len(_COMPILED) > 16:
        _COMPILED.clear()
    # the entry holds the weights' storage: while it exists, no other tensor can get that address,
    # so (address, version) names these exact values
    _COMPILED[key] = (weights.detach(), w)
    return w


def infer(kind: str, inputs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """<Z_q> without gradients through the compiled map: angles [B, n] or states [B, 2^n] -> [B, n]."""
    n = weights.shape[1]
    x = _embed_angles(inputs, weights[0, :, 0]) if kind == "angle" else inputs
    return _readout(x @ compiled_map(kind, weights), n)
