"""Stages 2-5: anchors on a voxel grid, a sphere sample around each, the classifier's score of
each, and the segmenter's labels on the best ones; the network batched in one place."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointvotenet.config import Config, ProposalConfig, first_sample_points, scoring_points
from pointvotenet.detection.scene import SceneFeatures
from pointvotenet.geometry.features import SceneCloud, smallest_eigenvector
from pointvotenet.geometry.neighbourhoods import Neighbourhoods, sphere_neighbourhoods


@dataclass
class Proposal:
    """The scene as the proposal stage left it: its stage-1 features, the anchors, each
    anchor's first sphere sample (the prescreen's, with one) and the classifier's logit of the
    object being there.

    Anchors are ranked by logit: float32 probabilities saturate at exactly 1.0 for logits above
    about 17, and a tie among hundreds of anchors would be broken by their order in the grid.
    """

    prepared: SceneFeatures
    anchors: np.ndarray
    indices: np.ndarray
    logits: np.ndarray

    @property
    def probability(self) -> np.ndarray:
        """``(A,) float64`` object probabilities from the logits (no float32 saturation)."""
        return 1.0 / (1.0 + np.exp(-self.logits.astype(np.float64)))

    def ranked(self) -> np.ndarray:
        """Anchor indices, highest logit first (ties, if any, by anchor order)."""
        return best_first(self.logits)


def best_first(logits: np.ndarray) -> np.ndarray:
    """Indices of ``logits``, highest first (ties, if any, by index)."""
    return np.argsort(-logits, kind="stable")


class PointNet:
    """The trained network on sphere samples: object logits (in batches) and point labels.

    Each sample's coordinates are centred on its mean, as in training.
    """

    def __init__(self, net, device: str, config: ProposalConfig) -> None:
        import torch

        self.net, self.device, self.config, self._torch = net, device, config, torch
        # A module (on GPUs) computes in its parameters' dtype; the folded copy casts inputs itself.
        self.input_dtype = next(net.parameters()).dtype if isinstance(net, torch.nn.Module) else torch.float32

    def _inputs(self, features: np.ndarray, indices: np.ndarray):
        torch = self._torch
        x = torch.from_numpy(features)[torch.from_numpy(indices)]  # (A, N, C), gathered in torch: faster than numpy
        x[:, :, :3] -= x[:, :, :3].mean(dim=1, keepdim=True)
        # (A, C, N) as a view of the point rows, which the folded network reads as they are.
        return x.permute(0, 2, 1).to(self.device, self.input_dtype)

    def classify(self, features: np.ndarray, indices: np.ndarray, batch: int | None = None) -> np.ndarray:
        """``(A,)`` float32 logits of the samples ``indices (A, N)`` into the scene's ``features``,
        ``batch`` samples a network call (default ``proposal.batch_size``)."""
        out, batch = [], batch or self.config.batch_size
        with self._torch.inference_mode():
            for lo in range(0, len(indices), batch):
                out.append(self.net.classify(self._inputs(features, indices[lo:lo + batch])).float().cpu().numpy())
        return np.concatenate(out)

    def segment(self, features: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """``(A, N)`` labels: 0 background, k + 1 for keypoint k."""
        with self._torch.inference_mode():
            _, seg = self.net(self._inputs(features, indices))
        return seg.argmax(dim=1).cpu().numpy()


class Proposer:
    """Stages 2-4, built once per model from the ``anchors``, ``sampling`` and ``proposal``
    config sections: anchors on a voxel grid of the scene, those worth scoring (enough points,
    not a plane), a sphere sample of the model's size around each, and their logits; with
    ``proposal.prescreen_points``, every anchor scored first on a smaller sample and only the
    best share again on the full one."""

    def __init__(self, config: Config, network: PointNet, radius: float) -> None:
        self.config, self.network, self.radius = config, network, radius

    @property
    def scored_points(self) -> int:
        """Points per sphere of the anchors' (final) scores (:func:`~pointvotenet.config.scoring_points`)."""
        return scoring_points(self.config)

    def sample(self, scene: SceneCloud, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Stages 2-3: ``(anchors (A, 3), indices (A, n))``, the sphere samples' scene points,
        ``n`` = :func:`~pointvotenet.config.first_sample_points` of them (the prescreen's, or
        :attr:`scored_points` without one); the anchors not worth scoring
        (:meth:`worth_scoring`, judged on these samples) left out."""
        c = self.config
        anchors = scene.thinned(c.anchors.voxel_m)  # the same grid for every object of a scene
        samples = self.neighbourhoods(scene, anchors, first_sample_points(c), rng)
        keep = self.worth_scoring(scene, samples)
        return anchors[keep], samples.indices[keep]

    def spheres(self, scene: SceneCloud, anchors: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
        """``(A, num_points)`` scene indices drawn uniformly from each anchor's sphere."""
        return self.neighbourhoods(scene, anchors, num_points, rng).indices

    def neighbourhoods(self, scene: SceneCloud, anchors: np.ndarray, num_points: int,
                       rng: np.random.Generator) -> Neighbourhoods:
        """:meth:`spheres` with each sphere's count of distinct scene points (up to ``num_points``)."""
        return sphere_neighbourhoods(scene.points, anchors, self.radius, num_points, rng, index=scene.radius_index())

    def score(self, features: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """Stage 4: the logits of each anchor's sample. A network call takes
        ``proposal.batch_size`` samples of :attr:`scored_points`, or as many points in smaller
        samples (the prescreen's)."""
        batch = max(1, self.config.proposal.batch_size * self.scored_points // max(indices.shape[1], 1))
        return self.network.classify(features, indices, batch)

    def rescored(self, logits: np.ndarray) -> np.ndarray:
        """The anchors a prescreen passes (their indices, best first): the best
        ``prescreen_keep`` share of the prescreen's logits, at least ``prescreen_min`` of them."""
        p = self.config.proposal
        count = min(len(logits), max(p.prescreen_min, int(np.ceil(p.prescreen_keep * len(logits)))))
        return best_first(logits)[:count]

    def rescore(self, scene: SceneCloud, features: np.ndarray, anchors: np.ndarray, logits: np.ndarray,
                rng: np.random.Generator, lap=lambda stage: None) -> np.ndarray:
        """After a prescreen: the passed anchors (:meth:`rescored`) scored on samples of
        :attr:`scored_points`; the others keep their prescreen logits, capped at the lowest
        of the new ones, so that every anchor scored twice ranks above them. ``lap`` as in
        :meth:`~pointvotenet.detection.detector.Detector.propose`."""
        passed = self.rescored(logits)
        indices = self.spheres(scene, anchors[passed], self.scored_points, rng)
        lap("anchors")
        final = logits.copy()
        final[passed] = self.score(features, indices)
        rest = np.ones(len(logits), bool)
        rest[passed] = False
        final[rest] = np.minimum(logits[rest], final[passed].min())
        lap("proposal")
        return final

    def worth_scoring(self, scene: SceneCloud, samples: Neighbourhoods) -> np.ndarray:
        """Anchors worth scoring, judged on their first sphere samples (0 = no pruning): at
        least ``anchors.min_points`` distinct scene points in the sphere (exact: the sample
        holds every point of a sphere smaller than it, and ``min_points`` may not exceed its
        size, :func:`~pointvotenet.config.check_ranges`), and not a plane (the surface
        variation of the sampled points at least ``anchors.min_variation``).

        The samples are drawn anyway for scoring, so this costs a covariance per anchor;
        the pruned ones' samples are the only extra work (a search of every sphere in the
        scene thinned to 1 cm did the same before, at two fifths of the anchors stage's time
        on a real frame; docs/results.md, session 40).
        """
        a = self.config.anchors
        keep = samples.counts >= a.min_points
        if a.min_variation > 0:
            points = scene.points[samples.indices]  # (A, n, 3)
            centred = points - points.mean(axis=1, keepdims=True)
            cov = np.matmul(centred.transpose(0, 2, 1), centred) / points.shape[1]  # twice einsum's speed
            _, variation = smallest_eigenvector(cov)
            keep &= (samples.counts >= 4) & (variation >= a.min_variation)
        return keep
