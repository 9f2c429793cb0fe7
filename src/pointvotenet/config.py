"""Typed configuration: one section per pipeline stage under one root.

The defaults of every field are the paper's values (Hagelskjaer & Buch, section 2), so
``Config()`` *is* the ``paper`` preset. Other presets change named fields only; every run and
checkpoint saves the whole config as YAML next to its results.

Units: lengths in metres (suffix ``_m``), angles in degrees (suffix ``_deg``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np
import yaml

from pointvotenet import atomic
from pointvotenet.errors import ConfigError


@dataclass
class FeatureConfig:
    """Per-point scene features (paper 2.2: PCL normals/curvature, 1 cm support)."""

    normal_radius_m: float = 0.01
    max_neighbours: int = 64
    # Ours, for speed: scenes are thinned to this voxel size (centroids, colours averaged)
    # before features, in training and detection alike (0: keep every point, the paper).
    scene_voxel_m: float = 0.0


@dataclass
class ObjectConfig:
    """Object representation: surface keypoints on a voxel grid (paper 2.1)."""

    keypoint_voxel_m: float = 0.025
    surface_samples: int = 20000
    continuous_symmetry_step_deg: float = 5.0


@dataclass
class AnchorConfig:
    """Candidate object centres: the scene voxel-gridded (paper 2.1).

    Pruning is ours, for speed (0 = off, the paper): anchors whose sphere holds fewer than
    ``min_points`` scene points, or whose sphere is nearly planar (surface variation of the
    sampled points below ``min_variation``; a plane has 0), are not scored. Both are read from
    the anchor's first sphere sample, so ``min_points`` may not exceed its points.
    """

    voxel_m: float = 0.025
    min_points: int = 0
    min_variation: float = 0.0


@dataclass
class SamplingConfig:
    """Sphere samples around anchors and training points (paper 2.1, 2.2)."""

    num_points: int = 2048
    radius_diagonal_factor: float = 0.6


@dataclass
class NetworkConfig:
    """PointNet with one shared encoder, a classification and a segmentation head."""

    encoder_widths: tuple[int, ...] = (64, 64, 64, 128, 1024)
    # The segmenter joins the output of this many encoder layers to the global feature.
    point_feature_layer: int = 2
    classifier_widths: tuple[int, ...] = (512, 256)
    segmenter_widths: tuple[int, ...] = (512, 256, 128)
    dropout: float = 0.3
    input_transform: bool = True
    # Our choice, not the paper's (its inputs were millimetres): metres times 10 enter the network.
    xyz_scale: float = 10.0
    input_transform_widths: tuple[int, ...] = (64, 128, 1024)


@dataclass
class TrainingConfig:
    """Training-set generation and optimisation (paper 2.2 and section 3)."""

    foreground_threshold_m: float = 0.01
    background_threshold_m: float = 0.02
    positives_per_instance: int = 20
    easy_negatives_per_instance: int = 20
    hard_negatives_per_instance: int = 10
    background_swap_positives: int = 20
    # The paper swaps each positive's background 3 times for the small LINEMOD training set
    # and once otherwise (which gives its count of 60 augmented examples).
    background_swap_repeats: int = 1
    no_background_positives: int = 20
    mixed_background_negatives: int = 20
    object_shift_m: float = 0.01
    keypoint_segments_removed: int = 2
    background_shift_diagonal_factor: float = 0.5
    # The paper jitters mm coordinates with sigma 0.01, i.e. 0.01 mm; in metres:
    jitter_xyz_m: float = 1e-5
    jitter_feature: float = 0.01
    classification_weight: float = 0.15
    segmentation_weight: float = 0.85
    learning_rate: float = 0.001
    adam_beta1: float = 0.9
    batch_size: int = 16
    epochs: int = 80
    # Ours (the paper keeps one learning rate): the last decay_epochs epochs run at
    # learning_rate * decay_factor (0: no decay).
    decay_epochs: int = 0
    decay_factor: float = 0.1
    validation_fraction: float = 0.1
    # The arithmetic of the training steps' matrix products (float32, bfloat16 or auto, as
    # proposal.network_dtype): bfloat16 autocast keeps the weights, the optimiser and the
    # losses in float32.
    network_dtype: str = "float32"
    # Ours (empty: the paper, every batch at sampling.num_points): each training batch is cut
    # to a point count drawn from this tuple (a count listed twice is drawn twice as often):
    # a uniform random share of each example's points, centred again, as the proposal scores
    # its smaller sphere samples (its prescreen's and num_points); a count of at least the
    # examples' points keeps them all.
    point_counts: tuple[int, ...] = ()


@dataclass
class ProposalConfig:
    """Anchor scoring and the anchors passed on to segmentation (paper 2.1)."""

    top_k: int = 16
    batch_size: int = 64
    # Ours: no detection when the best anchor's object probability is below this.
    min_probability: float = 0.5
    # Ours, for speed: points per sphere when scoring anchors (0: all sampling.num_points).
    num_points: int = 0
    # Ours, for speed (0 = off, the paper): every anchor is first scored on a sample of this
    # many points, and only the best prescreen_keep share of them (at least prescreen_min) is
    # scored again on num_points; the others rank below every one scored twice.
    prescreen_points: int = 0
    prescreen_keep: float = 0.25
    prescreen_min: int = 64
    # The network's arithmetic at inference (classifier and segmenter): float32, bfloat16, or
    # auto (bfloat16 where the CPU has AMX or AVX512-BF16, or the GPU supports it; else float32).
    network_dtype: str = "float32"


@dataclass
class VotingConfig:
    """Rotational subgroup voting (Buch et al., ICCV 2017; the formulas in docs/design.md).

    ``normals_per_keypoint`` > 1 is ours (1 = the paper's mean normal): a keypoint whose voxel
    spans an edge or a thin part keeps the normals of up to that many faces, at least
    ``normal_min_share`` of its surface and ``normal_min_angle_deg`` apart, and each of its
    correspondences votes once per normal (:func:`pointvotenet.model.keypoints.keypoint_normal_sets`).
    """

    num_angles: int = 60
    sigma_translation_m: float = 0.01
    sigma_rotation_deg: float = 22.5
    rotation_cutoff_deg: float = 45.0
    translation_cutoff_sigmas: float = 2.0
    two_stage_candidates: int = 2000
    average_neighbours: bool = True
    max_correspondences: int = 2048
    normals_per_keypoint: int = 1
    normal_min_share: float = 0.15
    normal_min_angle_deg: float = 30.0
    # Ours (1 = the paper's densest vote): each anchor also gives up to modes - 1 more poses,
    # the densest votes outside the kernel's reach of the ones already taken, each refined and
    # verified like the first.
    modes: int = 1


@dataclass
class IcpConfig:
    """Coarse-to-fine ICP: one run per correspondence distance, shrinking."""

    distances_m: tuple[float, ...] = (0.02, 0.01, 0.005)
    iterations_per_distance: int = 30
    model_points: int = 2000


@dataclass
class VerificationConfig:
    """Multi-modal localisation loss l_loc = l_geometric * l_color / s_KDE (paper 2.1)."""

    occlusion_tolerance_m: float = 0.01
    model_points: int = 2000
    # Poses with a larger l_loc are not reported; set per run by calibration (inf: all are).
    max_l_loc: float = float("inf")
    min_visible_points: int = 30
    # Not in the paper: divide l_loc by (the fraction of the anchor's segmented foreground
    # points within explained_distance_m of the posed model) to this power; 0 = the paper.
    explained_exponent: float = 0.0
    explained_distance_m: float = 0.01
    # Not in the paper: model points on pixels without depth count as hidden, not visible.
    missing_depth_hides: bool = False
    # Not in the paper: the scene's dominant plane (RANSAC, inliers within support_plane_distance_m,
    # at least support_plane_min_fraction of the points) is a support: model points more than
    # occlusion_tolerance_m behind it are inside it, not hidden by it.
    support_plane: bool = False
    support_plane_distance_m: float = 0.005
    support_plane_min_fraction: float = 0.2
    # Not in the paper: l_color compares the scene colours with the model colours times the one
    # brightness gain in [color_gain_min, color_gain_max] that fits them best (camera exposure and
    # light strength are not colour errors); 1 and 1 = the paper's plain RGB distance.
    color_gain_min: float = 1.0
    color_gain_max: float = 1.0
    # Not in the paper: model points that project outside the depth image count as hidden.
    out_of_image_hides: bool = False
    # Not in the paper: model points seen more obliquely than this (degrees between the normal
    # and the ray to the camera) count as hidden; 90 = the paper (only back faces).
    max_view_angle_deg: float = 90.0
    # Not in the paper: divide l_loc by the anchor's object probability to this power; 0 = the paper.
    probability_exponent: float = 0.0
    duplicate_distance_diagonal_factor: float = 0.3
    # Not in the paper: divide l_loc by the share of the pose's rendered silhouette that the
    # depth image explains (pointvotenet.detection.depth_check) to this power (0: the paper). Surface
    # samples (depth_points of them) are splatted in cells of depth_cell_spacings times their
    # spacing; a cell is an inlier within depth_tolerance_m of the observed depth; the share
    # counts occluded cells (observed in front) with occluded_weight and cells without depth
    # with missing_weight; inliers are weighted by normal agreement (0 at
    # depth_normal_max_angle_deg) and colour agreement (Gaussian of sigma depth_color_sigma
    # after the per-channel gain within color_gain_min..max). Fewer than min_depth_cells
    # cells: nothing explained.
    depth_exponent: float = 0.0
    depth_points: int = 4000
    depth_cell_spacings: float = 1.5
    depth_tolerance_m: float = 0.01
    occluded_weight: float = 0.5
    missing_weight: float = 0.5
    depth_normal_max_angle_deg: float = 60.0
    depth_color_sigma: float = 0.15
    min_depth_cells: int = 20
    # Not in the paper: the silhouette's edge read against the image. At each edge cell of the
    # rendered silhouette the observed depth boundary_probe_m outside it is probed; where the
    # observed surface goes on at the model's depth (within depth_tolerance_m; not on the
    # support plane), the model does not end where the image says something ends. The share
    # explained is multiplied by (1 - that share of the probes with depth) to the power
    # boundary_exponent (0: not read).
    boundary_probe_m: float = 0.01
    boundary_exponent: float = 0.0
    # Not in the paper: in a model set, two accepted poses of different objects whose inlier
    # pixels overlap by more than conflict_overlap of the smaller claim cannot both be right;
    # the better-explained one is kept (pointvotenet.detection.model_set).
    exclusive_pixels: bool = False
    conflict_overlap: float = 0.3


def loss_name(v: VerificationConfig) -> str:
    """What l_loc is, as a calibration records it: ``l_loc``, or ``l_loc/explained^A`` when it
    is divided by the depth image's share explained to the power A, with ``, edges^B`` when
    that share is reduced by the silhouette's edges to the power B."""
    if v.depth_exponent <= 0:
        return "l_loc"
    edges = f", edges^{v.boundary_exponent:g}" if v.boundary_exponent > 0 else ""
    return f"l_loc/explained^{v.depth_exponent:g}{edges}"


@dataclass
class CalibrationConfig:
    """How ``pointvotenet calibrate`` sets a run's detection threshold (not in the paper)."""

    # A best pose is right under this ADD(-S) / diameter.
    error_diameter: float = 0.1
    # The threshold is at most this many times the largest l_loc it keeps.
    margin: float = 2.0
    # At most this many frames without the object (evenly spread over the split) give the false poses.
    absent_frames: int = 48
    # Count a wrong best pose on a frame with the object as a false one: a tighter threshold,
    # fewer reported poses wrong, at a cost in recall (docs/design.md, "The calibrated threshold").
    wrong_as_false: bool = False
    # Also run each validation frame with the object erased (its pixels without depth), the
    # best pose there a false one: frames without the object where every frame shows it.
    erase_object: bool = False
    # Fit a logistic acceptor on the verification's evidence (pointvotenet.detection.acceptance): the right
    # best poses against the false ones (the validation frames are then also run with the
    # object erased); a pose is reported when its probability of being right is at least
    # min_probability. Without it (the paper), the l_loc threshold decides.
    acceptor: bool = False
    min_probability: float = 0.5


@dataclass
class Config:
    """Root configuration; ``Config()`` is the paper preset."""

    name: str = "paper"
    features: FeatureConfig = field(default_factory=FeatureConfig)
    object: ObjectConfig = field(default_factory=ObjectConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    proposal: ProposalConfig = field(default_factory=ProposalConfig)
    voting: VotingConfig = field(default_factory=VotingConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)


def _paper() -> Config:
    return Config()


def _cpu() -> Config:
    """Trains one object to a useful detector in about 10 minutes on two CPU cores.

    512 points per sphere, a 256-wide encoder without the input transform, 8 epochs of batch
    32 at twice the paper's learning rate and a 9th at a tenth of it, each batch cut to 64,
    256 or 512 points (512 twice as often), the counts the detector scores spheres at; scenes
    thinned to 4 mm; anchors every 4 cm, those on nearly
    empty or planar spheres pruned, the rest scored on 64 of their points and the best quarter
    again on 256, the network in
    bfloat16 where the hardware computes it fast (trained with bfloat16 autocast there too); ICP of 500 model
    points, 20 iterations per distance; voting with 30 angles, 64 candidate cells, at most 300
    correspondences per anchor and the normals of up to two faces per keypoint, and two poses
    per anchor, the densest vote and the densest one outside its reach (neither in the
    paper). Verification adds nine things the paper does not have:
    model points on pixels without depth, outside the image or seen more than 75 degrees
    off their normal count as hidden, l_loc is divided by the squared fraction of the
    anchor's foreground points the pose explains and by the square of the anchor's object
    probability, model points inside the scene's dominant plane (the table) count against
    the pose, and l_color forgives a brightness gain of 0.5-2 (docs/results.md); and l_loc is
    divided by the squared share of the pose's rendered silhouette that the depth image
    explains, and in a model set two accepted poses of different objects on the same pixels
    leave only the better-explained one (docs/design.md). Calibration fits an acceptor, which
    decides which poses are reported instead of the l_loc threshold (pointvotenet.detection.acceptance).
    """
    c = Config(name="cpu")
    c.sampling.num_points = 512
    c.network.encoder_widths = (32, 64, 64, 128, 256)
    c.network.classifier_widths = (128, 64)
    c.network.segmenter_widths = (128, 64)
    c.network.input_transform = False
    c.training.batch_size = 32
    c.training.learning_rate = 0.002
    c.training.epochs = 9
    c.training.decay_epochs = 1
    c.training.point_counts = (64, 256, 512, 512)
    c.features.scene_voxel_m = 0.004
    c.proposal.num_points = 256
    c.proposal.prescreen_points = 64
    c.proposal.network_dtype = "auto"
    c.training.network_dtype = "auto"
    c.anchors.voxel_m = 0.04
    c.anchors.min_points = 64
    c.anchors.min_variation = 0.005
    c.voting.num_angles = 30
    c.voting.two_stage_candidates = 64
    c.voting.max_correspondences = 300
    c.voting.normals_per_keypoint = 2
    c.voting.modes = 2
    c.icp.model_points = 500
    c.icp.iterations_per_distance = 20
    c.verification.missing_depth_hides = True
    c.verification.explained_exponent = 2.0
    c.verification.support_plane = True
    c.verification.color_gain_min = 0.5
    c.verification.color_gain_max = 2.0
    c.verification.out_of_image_hides = True
    c.verification.max_view_angle_deg = 75.0
    c.verification.probability_exponent = 2.0
    c.verification.depth_exponent = 2.0
    c.verification.boundary_exponent = 1.0
    c.verification.exclusive_pixels = True
    c.calibration.acceptor = True
    return c


def _fast() -> Config:
    """The ``cpu`` preset on scenes thinned to 6 mm instead of 4 mm: about half the points
    for features, sphere queries and ICP (train with it: the features change with the thinning)."""
    c = _cpu()
    c.name = "fast"
    c.features.scene_voxel_m = 0.006
    return c


PRESETS = {"paper": _paper, "cpu": _cpu, "fast": _fast}
# What `train` and the demo use unless told otherwise: the fastest preset, measured on six
# built-in objects (docs/results.md).
DEFAULT_PRESET = "fast"


def preset(name: str) -> Config:
    """Return a fresh config of the named preset (``paper``, ...)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None


def to_dict(config: Config) -> dict[str, Any]:
    """The config as plain Python types (tuples become lists), ready for YAML or JSON."""

    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def from_dict(data: dict[str, Any], source: str | Path = "<dict>") -> Config:
    """Build a config from nested dicts; unknown keys and wrong types are errors.

    Missing keys keep the defaults of the ``paper`` preset, or of ``data["name"]`` when that
    names another preset.
    """
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping of config sections", source)
    name = data.get("name", "paper")
    base = PRESETS[name]() if name in PRESETS else Config()
    config = _merge(base, _moved_keys(data, source), source, "")
    check_ranges(config, source)
    return config


NETWORK_DTYPES = ("float32", "bfloat16", "auto")
# Values that must be at least 1 (counts, sizes); every other number must be finite and not
# negative, except the threshold, which may be inf.
_AT_LEAST_ONE = {"max_neighbours", "surface_samples", "sampling.num_points", "batch_size", "epochs", "top_k", "num_angles",
                 "two_stage_candidates", "max_correspondences", "normals_per_keypoint", "iterations_per_distance",
                 "model_points", "positives_per_instance", "background_swap_repeats", "depth_points",
                 "min_depth_cells", "modes", "point_counts"}
_POSITIVE = {"normal_radius_m", "keypoint_voxel_m", "continuous_symmetry_step_deg", "voxel_m",
             "radius_diagonal_factor", "xyz_scale", "foreground_threshold_m", "background_threshold_m", "learning_rate",
             "sigma_translation_m", "sigma_rotation_deg", "rotation_cutoff_deg", "translation_cutoff_sigmas",
             "occlusion_tolerance_m", "max_l_loc", "error_diameter", "margin", "explained_distance_m",
             "depth_cell_spacings", "depth_tolerance_m", "depth_normal_max_angle_deg", "depth_color_sigma",
             "boundary_probe_m"}
_FRACTIONS = {"dropout", "validation_fraction", "adam_beta1", "decay_factor", "support_plane_min_fraction",
              "normal_min_share", "min_variation", "occluded_weight", "missing_weight", "conflict_overlap",
              "min_probability", "prescreen_keep"}


def scoring_points(config: Config) -> int:
    """Points per sphere of the anchors' (final) scores: ``proposal.num_points``, or all
    ``sampling.num_points`` when it is 0."""
    return config.proposal.num_points or config.sampling.num_points


def first_sample_points(config: Config) -> int:
    """Points of an anchor's first sphere sample, which the prescreen scores and the anchor
    pruning reads: ``proposal.prescreen_points``, or :func:`scoring_points` without a prescreen."""
    return config.proposal.prescreen_points or scoring_points(config)


def check_ranges(config: Config, source: str | Path = "<config>") -> None:
    """Refuse values no stage can use (a batch of 0, a negative learning rate, a NaN radius).

    Raises:
        ConfigError: naming the key, its value and the range it must lie in.
    """
    for section in fields(config):
        part = getattr(config, section.name)
        if not dataclasses.is_dataclass(part):
            continue
        for f in fields(part):
            key, value = f"{section.name}.{f.name}", getattr(part, f.name)
            values = value if isinstance(value, tuple) else (value,)
            for v in values:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    continue
                if f.name == "max_l_loc" and v == float("inf"):
                    continue
                if not np.isfinite(v) or v < 0:
                    raise ConfigError(f"{key} must be a finite number of at least 0, got {value}", source)
                if (f.name in _AT_LEAST_ONE or key in _AT_LEAST_ONE) and v < 1:
                    raise ConfigError(f"{key} must be at least 1, got {value}", source)
                if f.name in _POSITIVE and v <= 0:
                    raise ConfigError(f"{key} must be positive, got {value}", source)
                if f.name in _FRACTIONS and v > 1:
                    raise ConfigError(f"{key} must lie in [0, 1], got {value}", source)
    for section in ("training", "proposal"):
        name = getattr(config, section).network_dtype
        if name not in NETWORK_DTYPES:
            raise ConfigError(f"{section}.network_dtype must be one of {', '.join(NETWORK_DTYPES)}, got {name!r}", source)
    p = config.proposal
    scored = scoring_points(config)
    if p.prescreen_points and p.prescreen_points >= scored:
        raise ConfigError(f"proposal.prescreen_points ({p.prescreen_points}) must be fewer than the points the anchors "
                          f"are scored on ({scored}), or 0 for no prescreen", source)
    first = first_sample_points(config)
    if config.anchors.min_points > first:
        raise ConfigError(f"anchors.min_points ({config.anchors.min_points}) must not exceed the points of an anchor's first "
                          f"sphere sample ({first}), which the pruning reads", source)
    v = config.verification
    if v.color_gain_min > v.color_gain_max:
        raise ConfigError(f"verification.color_gain_min ({v.color_gain_min}) must not exceed color_gain_max ({v.color_gain_max})", source)


# Keys that lived in another section in configs written before, by their old place.
_MOVED = {("verification", "calibration_error_diameter"): ("calibration", "error_diameter"),
          ("verification", "calibration_margin"): ("calibration", "margin"),
          ("verification", "calibration_absent_frames"): ("calibration", "absent_frames")}
# Keys of older configs that no longer select anything, with the only value still accepted
# (None: any): the subset sphere search is always on (the same samples in distribution,
# neighbourhoods.SUBSET_OVERSAMPLE); the anchor pruning reads the anchors' own samples, not a
# thinned copy of the scene (prune_voxel_m); ICP is point-to-point, the paper's; the photometric change
# of the training colours and the object colours borrowed by clutter negatives were measured
# and removed (docs/design.md, "Object colours on clutter"): only their no-op values load.
_RETIRED = {("anchors", "subset_oversample"): None, ("anchors", "prune_voxel_m"): None, ("icp", "point_to_plane"): False,
            ("training", "colour_brightness_sigma"): 0.0, ("training", "colour_channel_sigma"): 0.0,
            ("training", "colour_saturation_min"): 1.0, ("training", "colour_saturation_max"): 1.0,
            ("training", "colour_borrow_fraction"): 0.0}


def _moved_keys(data: dict[str, Any], source: str | Path) -> dict[str, Any]:
    """A copy of ``data`` with keys of older configs in their current sections, retired ones dropped."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for (old_section, old_key), (section, key) in _MOVED.items():
        if isinstance(data.get(old_section), dict) and old_key in data[old_section]:
            value = data[old_section].pop(old_key)
            target = data.setdefault(section, {})
            if isinstance(target, dict):
                target.setdefault(key, value)
    for (section, key), accepted in _RETIRED.items():
        if isinstance(data.get(section), dict) and key in data[section]:
            value = data[section].pop(key)
            if accepted is not None and value != accepted:
                raise ConfigError(f"{section}.{key}: {value!r} is no longer available (only {accepted!r})", source)
    return data


def _merge(obj: Any, data: dict[str, Any], source: str | Path, prefix: str) -> Any:
    hints = get_type_hints(type(obj))
    names = {f.name for f in fields(obj)}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(f"unknown config key {prefix + key!r}", source)
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix + key!r} must be a mapping", source)
            _merge(current, value, source, f"{prefix}{key}.")
        else:
            setattr(obj, key, _coerce(value, hints[key], f"{prefix}{key}", source))
    return obj


def _coerce(value: Any, hint: Any, key: str, source: str | Path) -> Any:
    origin = getattr(hint, "__origin__", None)
    try:
        if origin is tuple:
            item = hint.__args__[0]
            return tuple(_coerce(v, item, key, source) for v in value)
        if hint is bool:
            if not isinstance(value, bool):
                raise TypeError
            return value
        if hint is int:
            if isinstance(value, bool) or not float(value).is_integer():
                raise TypeError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if hint is str:
            return str(value)
    except (TypeError, ValueError):
        pass
    else:
        return value
    raise ConfigError(f"{key!r} must be {getattr(hint, '__name__', hint)}, got {value!r}", source)


def save_config(config: Config, path: str | Path) -> None:
    """Write the config as YAML, atomically."""
    path = Path(path)
    text = yaml.safe_dump(to_dict(config), sort_keys=False)
    atomic.write_text(path, text)


def load_config(path: str | Path) -> Config:
    """Read a YAML config written by :func:`save_config` (or by hand)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config file not found", path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({exc.__class__.__name__})", path) from None
    return from_dict(data or {}, path)
