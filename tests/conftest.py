"""Shared fixtures: tiny synthetic data made by the tests themselves (no downloads)."""
from __future__ import annotations

import numpy as np
import pytest

from pointvotenet.geometry.transforms import make_transform
from pointvotenet.io.bop import BopSceneWriter, Camera, GtInstance, ObjectInfo, write_models
from pointvotenet.io.mesh import Mesh

K_SMALL = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]])


def box_mesh(size=(0.1, 0.06, 0.04), color=(0.8, 0.2, 0.1)) -> Mesh:
    """An axis-aligned box centred at the origin, outward-facing triangles, metres."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    f = np.array([
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ])
    return Mesh(v, f, np.tile(color, (len(v), 1)))


@pytest.fixture
def tiny_bop(tmp_path):
    """A two-frame BOP dataset with one box object, written by the writer."""
    root = tmp_path / "tiny"
    mesh = box_mesh()
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 2-fold symmetry about z
    info = ObjectInfo.from_mesh(1, mesh, symmetries_discrete=[flip])
    write_models(root, {1: (mesh, info)})
    writer = BopSceneWriter(root, "test", 0)
    rng = np.random.default_rng(0)
    for im_id in range(2):
        depth = np.full((48, 64), 0.8 + 0.01 * im_id)
        depth[:5] = 0.0
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        T = make_transform(np.eye(3), [0.01 * im_id, 0.0, 0.75])
        mask = np.zeros((48, 64), bool)
        mask[20:30, 25:40] = True
        writer.add_frame(im_id, Camera(K_SMALL, 1.0), depth, rgb, [GtInstance(1, T)], [mask],
                         [{"visib_fract": 0.5, "px_count_visib": int(mask.sum())}])
    return root


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    """Four 160x120 synthetic frames of built-in objects 1 (mug) and 4 (bracket)."""
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sources import builtin

    root = tmp_path_factory.mktemp("tiny_synth")
    config = SynthConfig(width=160, height=120, fx=143.0, fy=143.0, cx=80.0, cy=60.0, targets_per_scene=2, distractors=2)
    generate(root, [o for o in builtin() if o.obj_id in (1, 4)], 2, 2, seed=0, config=config, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_run(tiny_synth, tmp_path_factory):
    """A 2-epoch model of object 1 (mug) trained on ``tiny_synth``."""
    from test_training import _tiny_config

    from pointvotenet.training.train import train

    run = tmp_path_factory.mktemp("tiny_run") / "run"
    train(tiny_synth, 1, run, _tiny_config(2), seed=0, cache_dir=None, progress=False, log=lambda *_: None)
    return run


@pytest.fixture(scope="session")
def lone_drill(tmp_path_factory):
    """Two clean 320x240 frames of the built-in drill (5) alone on a table, no sensor noise."""
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sensor import SensorModel
    from pointvotenet.synth.sources import builtin

    root = tmp_path_factory.mktemp("lone_drill")
    config = SynthConfig(width=320, height=240, fx=286.0, fy=286.0, cx=160.0, cy=120.0, targets_per_scene=1,
                         distractors=0, occlusion=0.0, wall_probability=0.0, sensor=SensorModel(enabled=False))
    generate(root, [o for o in builtin() if o.obj_id == 5], 2, 1, seed=0, split="test", config=config, progress=False)
    return root
