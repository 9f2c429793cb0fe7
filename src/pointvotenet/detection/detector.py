"""The detector: PointVoteNet inference (paper 2.1), one stage per step, composed in ``detect``.

Each stage is built once from its config section and holds its per-model precomputation:
:class:`~pointvotenet.detection.proposal.Proposer` (anchors, sphere samples, classifier),
:class:`~pointvotenet.detection.proposal.PointNet` (the network, batched; the segmenter),
:class:`~pointvotenet.detection.voting.Voter`, :class:`~pointvotenet.detection.icp.Refiner` and
:class:`~pointvotenet.detection.verification.Verifier`.
"""
from __future__ import annotations

import time
import warnings
from collections import defaultdict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointvotenet.allocator import keep_freed_memory
from pointvotenet.config import NETWORK_DTYPES, Config, loss_name, preset
from pointvotenet.detection.acceptance import Acceptor
from pointvotenet.detection.depth_check import DepthCheck, ObservedImage
from pointvotenet.detection.icp import Refiner
from pointvotenet.detection.proposal import PointNet, Proposal, Proposer
from pointvotenet.detection.scene import SceneFeatures
from pointvotenet.detection.verification import Verifier
from pointvotenet.detection.voting import Voter
from pointvotenet.errors import InputError
from pointvotenet.geometry.features import prepare_scene
from pointvotenet.geometry.visibility import DepthBuffer
from pointvotenet.io.bop import Frame
from pointvotenet.io.cloud import MAX_SCENE_M, PointCloud, as_cloud, intrinsics_matrix
from pointvotenet.layout import RunFolder, stored_calibration
from pointvotenet.model.checkpoint import load_checkpoint

INFERENCE_SECTIONS = ("anchors", "proposal", "voting", "icp", "verification")
DEFAULT_K = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])


@dataclass
class Detection:
    """One detected instance with its stage diagnostics.

    Attributes:
        T_cam_model: ``(4, 4)`` pose, metres. ``score``: 1 / l_loc (higher is better).
        anchor_score: the classifier's object probability of the anchor it came from.
        num_correspondences, kde_score: the anchor's foreground points (its correspondences, before
            the voting's expansion to keypoint normals and its cap) and s_KDE.
        icp_fitness: inlier fraction of the last ICP stage.
        explained: fraction of the anchor's segmented foreground points near the posed model.
        l_geometric (m), l_color, l_loc: the verification losses (l_loc divided by the share
            of the silhouette that the depth image explains with ``verification.depth_exponent``).
        anchor_rank: the rank of its anchor among the classifier's (0: the best).
        depth: the comparison with the depth image
            (:class:`~pointvotenet.detection.depth_check.DepthCheck`), when it was made.
    """

    object_id: int
    T_cam_model: np.ndarray
    score: float
    anchor_score: float
    num_correspondences: int
    kde_score: float
    icp_fitness: float
    explained: float
    l_geometric: float
    l_color: float
    l_loc: float
    anchor_rank: int = 0
    depth: DepthCheck | None = field(default=None, repr=False)


@contextmanager
def everything_reported(detector) -> Iterator:
    """Within the block ``detector`` reports every verified pose: its acceptor and its l_loc
    threshold (``verification.max_l_loc``) are lifted, and both restored after (calibration
    and the benchmarks decide on the best poses themselves)."""
    saved = detector.config.verification.max_l_loc, detector.acceptor
    detector.config.verification.max_l_loc, detector.acceptor = float("inf"), None
    try:
        yield detector
    finally:
        detector.config.verification.max_l_loc, detector.acceptor = saved


@dataclass
class DetectionResult:
    """The detections of one scene (best first) and the seconds spent per stage."""

    detections: list[Detection]
    timings: dict[str, float] = field(default_factory=dict)


class Detector:
    """A trained PointVoteNet model of one object, ready to detect it.

    Args:
        run: a run folder (its ``best.pt``) or a checkpoint file.
        preset_name: replace the inference settings (anchors, proposal, voting, ICP,
            verification) by those of this preset; None keeps the checkpoint's. Scene
            thinning and features stay as trained.
        device: ``cpu`` or ``cuda``.
        seed: seeds the sphere sampling.
        network_dtype: ``float32``, ``bfloat16`` or ``auto`` for the network's arithmetic;
            None keeps the setting of the checkpoint (or of ``preset_name``).

    The first detector of a process sets glibc's malloc to keep freed memory for reuse
    (:func:`~pointvotenet.allocator.keep_freed_memory`; ``POINTVOTENET_KEEP_FREED_MEMORY=0``
    leaves it as it is).
    """

    def __init__(self, run: str | Path, preset_name: str | None = None, device: str = "cpu", seed: int = 0,
                 network_dtype: str | None = None):
        import torch

        from pointvotenet.model.network import FoldedPointVoteNet, torch_dtype

        keep_freed_memory()
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"--device {device} was asked for but no CUDA device is available")
        path = Path(run)
        path = RunFolder(path).best if path.is_dir() else path
        ckpt = load_checkpoint(path)
        self.checkpoint_path = path
        self.checkpoint = ckpt  # its config is self.config
        self.config: Config = ckpt.config
        if preset_name is not None:
            other = preset(preset_name)
            for section in INFERENCE_SECTIONS:
                setattr(self.config, section, getattr(other, section))
        self.acceptor: Acceptor | None = None  # with one, it decides instead of the l_loc threshold
        if preset_name is None:  # the run's calibration, made for this checkpoint's losses
            run = RunFolder(path.parent)
            stored = stored_calibration(run, ckpt.epoch, loss_name(self.config.verification))
            if stored is not None:
                self.config.verification.max_l_loc = stored[0]
                self.acceptor = self._acceptor(stored[1], run.calibration)
        self.model = ckpt.model
        self.use_rgb = ckpt.use_rgb
        self.device = device
        self.seed = seed
        net = ckpt.network()
        if network_dtype is not None:
            if network_dtype not in NETWORK_DTYPES:
                raise InputError(f"network dtype must be one of {', '.join(NETWORK_DTYPES)}, got {network_dtype!r}")
            self.config.proposal.network_dtype = network_dtype
        dtype = torch_dtype(self.config.proposal.network_dtype, device)
        # On the CPU, batch norm folded into matrix products (same outputs, faster).
        net = FoldedPointVoteNet(net, dtype) if device == "cpu" else net.to(device, dtype).eval()
        c, model = self.config, self.model
        rng = np.random.default_rng(seed)
        surface = len(model.surface_points)
        verify_points = rng.choice(surface, min(c.verification.model_points, surface), replace=False)
        icp_points = rng.choice(surface, min(c.icp.model_points, surface), replace=False)
        radius = c.sampling.radius_diagonal_factor * model.diagonal_m
        # The stages, each from its config section, with what it precomputes for this model.
        self.network = PointNet(net, device, c.proposal)
        self.proposer = Proposer(c, self.network, radius)
        self.voter = Voter(c.voting, model, device)
        self.refiner = Refiner(c.icp, model.surface_points[icp_points], model.surface_normals[icp_points])
        colors = model.surface_colors[verify_points] if (self.use_rgb and model.surface_colors is not None) else None
        all_colors = model.surface_colors if colors is not None else None
        self.verifier = Verifier(c.verification, model.surface_points[verify_points],
                                 model.surface_normals[verify_points], colors, model.surface_points, seed,
                                 model.surface_normals, all_colors)

    @property
    def object_id(self) -> int:
        return self.model.obj_id

    @property
    def scene_key(self) -> tuple:
        """What stage 1 depends on besides the cloud: equal keys, equal :class:`SceneFeatures`."""
        f = self.config.features
        return (f.normal_radius_m, f.max_neighbours, f.scene_voxel_m, self.use_rgb)

    def detect(self, cloud: PointCloud | np.ndarray, K: np.ndarray | Sequence[float] | None = None,
               image_size: tuple[int, int] | None = None, max_instances: int = 1, depth_m: np.ndarray | None = None,
               prepared: SceneFeatures | None = None, colors: np.ndarray | None = None,
               observed: ObservedImage | None = None) -> DetectionResult:
        """Detect the object in a camera-frame cloud (camera at the origin, looking down +z).

        Args:
            cloud: the scene, metres: a :class:`PointCloud` or an ``(N, 3)`` array; colours
                required when the model was trained with RGB. Normals and curvature are
                always estimated here, as in training.
            K: intrinsics of the camera for the occlusion test, ``(3, 3)`` or
                ``(fx, fy, cx, cy)`` in pixels (default: LINEMOD's, with a warning).
            image_size: ``(width, height)`` of that camera (default: 640 x 480).
            max_instances: 1 for the best pose, more for every verified pose after duplicate
                suppression.
            depth_m: the depth image the cloud came from, if any: the observed surface for
                the occlusion test and the depth comparison (otherwise rebuilt from the points).
            prepared: stage 1 of this cloud, made by a detector with the same
                :attr:`scene_key` (it is then not computed again, nor the cloud checked again).
            colors: with a points array, its ``(N, 3)`` RGB, uint8 or floats in [0, 1].
            observed: the frame as the depth comparison reads it (:meth:`observe`), when the
                caller has built it for several objects.
        """
        candidates, timings = self.candidates(cloud, K, image_size, depth_m, prepared, colors, observed)
        # The verification chooses, then the acceptance decides on what it chose: asking every
        # candidate would let the worst of many through (and calibration fits the chosen ones).
        chosen = self.select([d for d in candidates if np.isfinite(d.l_loc)], max_instances)
        return DetectionResult([d for d in chosen if self.accepts(d)], timings)

    def accepts(self, detection: Detection) -> bool:
        """Whether the detection is reported: by the run's calibrated acceptor when it has one,
        else by its l_loc under the threshold (``verification.max_l_loc``)."""
        if not np.isfinite(detection.l_loc):
            return False
        if self.acceptor is not None:
            return self.acceptor.accepts(detection)
        return bool(detection.l_loc <= self.config.verification.max_l_loc)

    @staticmethod
    def _acceptor(stored: dict | None, path: Path) -> Acceptor | None:
        if stored is None:
            return None
        try:
            return Acceptor.from_json(stored)
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"holds an acceptor this version cannot read ({error}); run 'pointvotenet calibrate' "
                             "again", path) from None

    def candidates(self, cloud: PointCloud | np.ndarray, K: np.ndarray | Sequence[float] | None = None,
                   image_size: tuple[int, int] | None = None, depth_m: np.ndarray | None = None,
                   prepared: SceneFeatures | None = None, colors: np.ndarray | None = None,
                   observed: ObservedImage | None = None, top_k: int | None = None,
                   depth_check: bool | None = None) -> tuple[list[Detection], dict[str, float]]:
        """Every verified pose, one per anchor passed to segmentation (``top_k``, default
        ``proposal.top_k``) and per voting mode of it (``voting.modes``), in anchor order,
        whatever its loss; and the seconds per stage.
        Arguments as :meth:`detect`'s; ``depth_check`` makes the depth comparison also when
        l_loc does not use it (default: only then)."""
        cloud = as_cloud(cloud, colors)
        if prepared is None:  # a prepared scene's cloud was checked by whoever prepared it
            self.check_cloud(cloud)
        if K is not None:
            K = intrinsics_matrix(K)
        else:
            warnings.warn("no intrinsics K: the occlusion test assumes a 640x480 camera with LINEMOD's focal "
                          "length 572.4 px", stacklevel=3)
        c = self.config
        timings: dict[str, float] = defaultdict(float)
        clock = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[stage] += now - clock
            clock = now

        rng = np.random.default_rng(self.seed)
        proposal = self.propose(cloud, rng, lap, prepared)  # stages 1-4
        if proposal is None:
            return [], dict(timings)
        prepared = proposal.prepared
        probability = proposal.probability
        top = proposal.ranked()[: top_k or c.proposal.top_k]
        if probability[top[0]] < c.proposal.min_probability:
            return [], dict(timings)
        indices = proposal.indices[top]
        if indices.shape[1] != c.sampling.num_points:  # the proposal's samples were smaller
            indices = self.proposer.spheres(prepared.scene, proposal.anchors[top], c.sampling.num_points, rng)
        labels = self.network.segment(prepared.features, indices)  # 5. correspondences
        lap("segmentation")
        if depth_check is None:
            depth_check = self.verifier.uses_depth
        if depth_check and observed is None:
            observed = self.observe(cloud, K, image_size, depth_m)
        verifier = self.verifier.scene(prepared, self._observed(cloud, K, image_size, depth_m),
                                       observed if depth_check else None)
        lap("verification")
        rows, matches = self.voter.matches(labels, indices, prepared.scene.points, prepared.scene.normals, rng)
        votes = self.voter(matches)  # 6. poses, every anchor at once
        lap("voting")
        refine = self.refiner.scene(prepared.icp())
        # voting.modes poses per anchor at most, each refined (7), then all verified at once (8).
        poses = [(a, voted, refine(voted.T_cam_model)) for a, densest in zip(rows, votes)
                 for voted in [densest, *densest.alternatives]]
        lap("icp")
        foregrounds = [indices[a][labels[a] > 0] for a, _, _ in poses]
        chances = [float(probability[top[a]]) for a, _, _ in poses]
        checks = verifier.each(np.array([icp.T_cam_model for _, _, icp in poses]), foregrounds,
                               [voted.density for _, voted, _ in poses], chances)
        lap("verification")
        candidates = [Detection(self.object_id, icp.T_cam_model, 1.0 / max(check.l_loc, 1e-12), chance, len(foreground),
                                voted.density, icp.fitness, check.explained, check.l_geometric, check.l_color,
                                check.l_loc, int(a), check.depth)
                      for (a, voted, icp), foreground, chance, check in zip(poses, foregrounds, chances, checks)]
        return candidates, dict(timings)

    def observe(self, cloud: PointCloud, K: np.ndarray | None, image_size: tuple[int, int] | None,
                depth_m: np.ndarray | None) -> ObservedImage:
        """The frame as the depth comparison reads it: depth and colours per pixel."""
        width, height = (depth_m.shape[1], depth_m.shape[0]) if depth_m is not None else (image_size or (640, 480))
        return ObservedImage.build(K if K is not None else DEFAULT_K, depth_m, cloud.points, cloud.colors,
                                   cloud.pixels, width, height)

    def _observed(self, cloud: PointCloud, K: np.ndarray | None, image_size: tuple[int, int] | None,
                  depth_m: np.ndarray | None) -> DepthBuffer:
        """The observed surface for the occlusion test: the depth image, or every input point."""
        f = self.config.verification
        if depth_m is not None and K is not None:
            return DepthBuffer.from_depth(K, depth_m, f.missing_depth_hides, f.out_of_image_hides)
        return DepthBuffer.from_points(cloud.points, K if K is not None else DEFAULT_K, *(image_size or (640, 480)))

    def prepare(self, cloud: PointCloud) -> SceneFeatures:
        """Stage 1: the scene thinned, with normals towards the camera and curvature (1 cm support)."""
        f = self.config.features
        scene = prepare_scene(cloud.points, cloud.colors if self.use_rgb else None, f.normal_radius_m,
                              f.max_neighbours, f.scene_voxel_m)
        return SceneFeatures(scene, scene.point_features(self.use_rgb))

    def propose(self, cloud: PointCloud, rng: np.random.Generator, lap=lambda stage: None,
                prepared: SceneFeatures | None = None) -> Proposal | None:
        """Stages 1-4: scene features (unless ``prepared``), anchors, sphere samples and the
        classifier's logits. ``lap(stage)`` is called at the end of each stage (for timing).
        None when no anchor is left.
        """
        if prepared is None:
            prepared = self.prepare(cloud)
            lap("features")
        anchors, indices = self.proposer.sample(prepared.scene, rng)  # 2-3
        lap("anchors")
        if len(anchors) == 0:
            return None
        logits = self.proposer.score(prepared.features, indices)  # 4
        lap("proposal")
        if self.config.proposal.prescreen_points:  # the best share scored again on full samples
            logits = self.proposer.rescore(prepared.scene, prepared.features, anchors, logits, rng, lap)
        return Proposal(prepared, anchors, indices, logits)

    def detect_frame(self, frame: Frame, max_instances: int = 1) -> DetectionResult:
        """:meth:`detect` on one BOP frame, its depth image serving the occlusion test."""
        if self.use_rgb:
            frame.require_rgb()
        depth = frame.depth_m()
        return self.detect(frame.cloud(self.use_rgb, depth), frame.camera.K, (depth.shape[1], depth.shape[0]),
                           max_instances, depth_m=depth)

    def check_cloud(self, cloud: PointCloud) -> None:
        """Refuse a cloud this detector cannot use: empty, not finite, in millimetres, or
        without colours for a model trained with RGB."""
        if len(cloud) == 0:
            raise InputError("the scene cloud is empty")
        if not np.all(np.isfinite(cloud.points)):
            raise InputError("the scene cloud holds NaN or inf points; drop them first")
        x, y, z = cloud.points.T  # column by column: NumPy's norm over rows of three is several times slower
        extent = float(np.sqrt(np.max(x * x + y * y + z * z)))
        if extent > MAX_SCENE_M:
            raise InputError(f"the scene reaches {extent:.4g} m from the camera: looks like millimetres; convert to metres")
        if self.use_rgb and cloud.colors is None:
            raise InputError("this model was trained with RGB but the scene has no colours; give an RGB cloud or retrain with --no-rgb")

    def select(self, candidates: list[Detection], max_instances: int) -> list[Detection]:
        """Lowest l_loc first; with several instances, drop poses near a better one."""
        ordered = sorted(candidates, key=lambda d: d.l_loc)
        chosen: list[Detection] = []
        limit = self.config.verification.duplicate_distance_diagonal_factor * self.model.diagonal_m
        for det in ordered:
            if len(chosen) >= max_instances:
                break
            if all(np.linalg.norm(det.T_cam_model[:3, 3] - d.T_cam_model[:3, 3]) > limit for d in chosen):
                chosen.append(det)
        return chosen


