"""Whether a verified pose is reported: a logistic acceptor fitted on the run's own evidence.

Not in the paper. The paper accepts a pose by its localisation loss under a threshold, but
l_loc has no fixed scale (its right poses span three decades on the LM-O objects: s_KDE grows
with the correspondences), so a threshold that keeps every right pose of the validation frames
also keeps poses on clutter and on the room of a real frame. The acceptor reads four numbers of
the pose that the verification has already computed, each of them meaningful on any frame:

- ``log l_loc``: the loss the candidates were ranked by;
- ``share explained``: the share of its silhouette that the depth image explains
  (:class:`~pointvotenet.detection.depth_check.DepthCheck`);
- ``free space``: the share of its silhouette cells where the camera sees through the model
  (the observed surface clearly behind it: the object cannot be there);
- ``foreground explained``: the share of the anchor's segmented foreground near the pose.

Calibration fits it per run (:func:`fit`): the right best poses of the validation frames
against the false ones, the best poses on frames without the object or with the object erased
(docs/design.md, "The calibrated acceptor"). A pose is reported when its probability of being
right is at least ``calibration.min_probability``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import minimize

FEATURES = ("log l_loc", "share explained", "free space", "foreground explained")
# The weights' L2 penalty on standardised features: with 15-20 frames of each kind per
# object, it keeps one lucky feature from taking the whole decision (1 and 5 gave the same
# held-out errors on the third hard split; docs/results.md).
L2 = 1.0
# Fewer right or false poses than this: no acceptor is fitted (the l_loc threshold decides).
MIN_EACH = 5
# l_loc of a pose with too few visible points is infinite: its log is capped here.
MAX_LOG_L_LOC = 0.0


class Evidence(Protocol):
    """What the acceptor reads of a :class:`~pointvotenet.detection.detector.Detection`."""

    l_loc: float
    explained: float
    depth: object


def evidence(detection: Evidence) -> np.ndarray:
    """The ``(4,)`` features of :data:`FEATURES`; NaN when the pose has no depth comparison."""
    check = detection.depth
    if check is None:
        return np.full(len(FEATURES), np.nan)
    cells = max(check.cells, 1)
    log_loss = min(float(np.log(max(detection.l_loc, 1e-30))), MAX_LOG_L_LOC)
    return np.array([log_loss, check.explained, check.violations / cells, detection.explained])


@dataclass
class Acceptor:
    """Logistic regression on standardised :data:`FEATURES`: p = sigmoid(w . (x - mean) / scale + b)."""

    mean: list[float]
    scale: list[float]
    weights: list[float]
    bias: float
    min_probability: float = 0.5

    def probability(self, detection: Evidence) -> float:
        """The probability that the pose is right; 0 without a depth comparison."""
        x = evidence(detection)
        if not np.all(np.isfinite(x)):
            return 0.0
        z = float(np.dot(self.weights, (x - np.asarray(self.mean)) / np.asarray(self.scale)) + self.bias)
        return float(1.0 / (1.0 + np.exp(-z)))

    def accepts(self, detection: Evidence) -> bool:
        return self.probability(detection) >= self.min_probability

    def to_json(self) -> dict:
        return asdict(self) | {"features": list(FEATURES)}

    @staticmethod
    def from_json(data: dict) -> "Acceptor":
        """The inverse of :meth:`to_json`; ``ValueError`` when the features are not this version's."""
        if list(data.get("features", [])) != list(FEATURES):
            raise ValueError(f"the acceptor reads {data.get('features')}, not {list(FEATURES)}")
        fields = {k: data[k] for k in ("mean", "scale", "weights", "bias", "min_probability")}
        acceptor = Acceptor(**fields)
        if not all(len(getattr(acceptor, k)) == len(FEATURES) for k in ("mean", "scale", "weights")):
            raise ValueError(f"the acceptor needs {len(FEATURES)} means, scales and weights")
        return acceptor


def fit(right: list[Evidence], false: list[Evidence], min_probability: float = 0.5) -> Acceptor | None:
    """The acceptor that tells the ``right`` poses from the ``false`` ones (each class weighted
    equally, L2 penalty :data:`L2`); None with fewer than :data:`MIN_EACH` of either (or poses
    without a depth comparison)."""
    pos = np.array([evidence(d) for d in right]).reshape(-1, len(FEATURES))
    neg = np.array([evidence(d) for d in false]).reshape(-1, len(FEATURES))
    pos, neg = pos[np.all(np.isfinite(pos), axis=1)], neg[np.all(np.isfinite(neg), axis=1)]
    if len(pos) < MIN_EACH or len(neg) < MIN_EACH:
        return None
    X = np.concatenate([pos, neg])
    y = np.concatenate([np.ones(len(pos)), np.zeros(len(neg))])
    weight = np.where(y == 1, 0.5 / len(pos), 0.5 / len(neg)) * len(y)  # both classes count the same
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = Z @ w[:-1] + w[-1]
        value = np.sum(weight * (y * np.logaddexp(0, -z) + (1 - y) * np.logaddexp(0, z))) + 0.5 * L2 * w[:-1] @ w[:-1]
        residual = weight * (1.0 / (1.0 + np.exp(-z)) - y)
        grad = np.concatenate([Z.T @ residual + L2 * w[:-1], [residual.sum()]])
        return float(value), grad

    w = minimize(loss, np.zeros(Z.shape[1] + 1), jac=True, method="L-BFGS-B").x
    return Acceptor(mean.tolist(), scale.tolist(), w[:-1].tolist(), float(w[-1]), min_probability)
