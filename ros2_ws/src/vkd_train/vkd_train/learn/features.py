"""``vkd features --bag BAG ...``: what the Amplitude VQC's embedding sees of a teacher's frozen features.

The amplitude head encodes phi in R^512 as the 9-qubit state phi / ||phi||: the norm is discarded and
the direction is all it has. For the recorded features of each bag this prints:

* ``zero``: the share of exactly-zero features (after the encoder's final ReLU), and ``dead``: the share
  of the 512 features that are zero on every recorded step;
* ``norm_cv``: the spread of ||phi|| over steps (standard deviation / mean), i.e. what normalising throws away;
* ``top8`` / ``top32``: the mean share of ||phi||^2 carried by the 8 / 32 largest components of a step
  (a state close to a few basis states), and ``participation``: the effective number of components,
  (sum phi_i^2)^2 / sum phi_i^4, averaged over steps;
* ``probe_direction`` / ``probe_features``: how well the teacher's action is told from the direction
  alone against the standardised features: nearest-centroid accuracy on held-out steps (every 5th step
  with a non-zero phi held out, the same steps for both; centroids of the others), a cheap linear read
  of what an embedding can use. There is no randomness (``--seed`` is accepted like every command's).
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from vkd_env.errors import VkdError


def _probe(x: np.ndarray, y: np.ndarray, cosine: bool) -> float:
    test = np.arange(len(x)) % 5 == 0
    classes = np.unique(y[~test])
    if len(classes) < 2 or not test.any():
        return float("nan")
    cents = np.stack([x[~test & (y == c)].mean(0) for c in classes])
    xt = x[test]
    if cosine:
        cents = cents / np.linalg.norm(cents, axis=1, keepdims=True).clip(1e-12)
        score = xt @ cents.T
    else:
        score = -((xt[:, None, :] - cents[None]) ** 2).sum(-1)
    return float((classes[score.argmax(1)] == y[test]).mean())


def statistics(features: np.ndarray, actions: np.ndarray) -> dict:
    """The numbers above for [N, 512] float features and the teacher's [N] actions."""
    phi = np.asarray(features, dtype=np.float64)
    if phi.ndim != 2 or len(phi) < 10:
        raise VkdError(f"need at least 10 recorded feature vectors, got {phi.shape}", "pass a KD bag with more steps")
    sq = phi ** 2
    norm2 = sq.sum(1)
    live = norm2 > 0
    share = np.sort(sq[live], axis=1)[:, ::-1] / norm2[live, None]
    norm = np.sqrt(norm2)
    direction = phi[live] / norm[live, None]
    std = (phi - phi.mean(0)) / phi.std(0).clip(1e-12)
    return {"steps": int(len(phi)), "zero": float((phi == 0).mean()), "dead": float((phi == 0).all(0).mean()),
            "norm_mean": float(norm.mean()), "norm_cv": float(norm.std() / max(norm.mean(), 1e-12)),
            "top8": float(share[:, :8].sum(1).mean()), "top32": float(share[:, :32].sum(1).mean()),
            "participation": float((norm2[live] ** 2 / (sq[live] ** 2).sum(1)).mean()),
            "probe_direction": _probe(direction, np.asarray(actions)[live], cosine=True),
            "probe_features": _probe(std[live], np.asarray(actions)[live], cosine=False)}  # the same steps


def run(args: argparse.Namespace) -> int:
    from vkd_train.bags import dataset as ds
    from vkd_train.bags.provenance import read as provenance

    rows = []
    for bag in args.bag:
        data = ds.load([bag])
        teacher = provenance(bag).get("teacher", "?")
        rows.append({"bag": bag, "teacher": teacher, **statistics(data.features, data.actions)})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'bag':34s} {'steps':>6s} {'zero':>5s} {'dead':>5s} {'|phi|':>6s} {'cv':>5s} {'top8':>5s} {'top32':>5s} "
          f"{'PR':>6s} {'probe dir':>9s} {'probe phi':>9s}")
    for r in rows:
        print(f"{r['bag'][-34:]:34s} {r['steps']:6d} {r['zero']:5.2f} {r['dead']:5.2f} {r['norm_mean']:6.2f} {r['norm_cv']:5.2f} "
              f"{r['top8']:5.2f} {r['top32']:5.2f} {r['participation']:6.1f} {r['probe_direction']:9.3f} {r['probe_features']:9.3f}")
    return 0
