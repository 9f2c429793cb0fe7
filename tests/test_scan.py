"""Objects given as scans: point clouds without faces, their surface reconstructed."""
import warnings

import numpy as np
import pytest

from pointvotenet.errors import MeshError
from pointvotenet.io.cloud import PointCloud, write_cloud
from pointvotenet.io.mesh import sample_surface
from pointvotenet.io.scan import MIN_SCAN_POINTS, mesh_from_scan
from pointvotenet.synth.objects import builtin_objects


def _scan(obj_id: int, count: int, seed: int = 0):
    mesh = builtin_objects()[obj_id].mesh
    return mesh, *sample_surface(mesh, count, np.random.default_rng(seed))


def test_a_dense_scan_with_normals_and_colours_gives_a_close_coloured_surface():
    mesh, points, normals, colors = _scan(1, 20000)
    rec = mesh_from_scan(points, normals, colors)
    assert len(rec.mesh.faces) > 1000 and rec.had_normals
    assert rec.mesh.vertex_colors is not None
    assert rec.surface_to_points_mean_m < 0.01 * mesh.diagonal
    assert rec.points_to_surface_p95_m < 0.02 * mesh.diagonal
    # The colours follow the points': the reconstruction's mean colour is the scan's.
    assert np.allclose(rec.mesh.vertex_colors.mean(axis=0), colors.mean(axis=0), atol=0.05)


def test_a_sparse_scan_without_normals_gives_a_coarser_surface_near_it():
    mesh, points, _, _ = _scan(5, 800)
    rec = mesh_from_scan(points)
    assert not rec.had_normals and rec.depth == 5
    assert rec.surface_to_points_mean_m < 0.04 * mesh.diagonal
    assert rec.points_to_surface_p95_m < 0.04 * mesh.diagonal


def test_a_cloud_too_sparse_to_mesh_is_refused_with_the_number_needed():
    _, points, _, _ = _scan(1, MIN_SCAN_POINTS - 1)
    with pytest.raises(MeshError, match=f"at least {MIN_SCAN_POINTS} points"):
        mesh_from_scan(points, source="scan.ply")


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_synth_takes_a_scan_file_as_an_object_and_says_so(tmp_path, suffix):
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sources import resolve

    _, points, _, colors = _scan(1, 3000)
    path = tmp_path / f"scan{suffix}"
    write_cloud(PointCloud(points, colors), path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        objects = resolve(str(path), units="m")
    said = [str(w.message) for w in caught if "reconstructed" in str(w.message)]
    assert len(said) == 1 and str(path) in said[0] and "mm" in said[0]
    assert len(objects) == 1 and len(objects[0].mesh.faces) > 500 and objects[0].mesh.vertex_colors is not None
    config = SynthConfig(width=160, height=120, fx=143.0, fy=143.0, cx=80.0, cy=60.0, targets_per_scene=1, distractors=1)
    generate(tmp_path / "ds", objects, 1, 1, seed=0, config=config, progress=False)
    frame = next(BopDataset(tmp_path / "ds").frames("train"))
    assert [i.obj_id for i in frame.instances] == [1]
    assert len(BopDataset(tmp_path / "ds").load_model(1).faces) == len(objects[0].mesh.faces)


def test_a_scan_object_trains_and_detects(tmp_path):
    from test_training import _tiny_config

    from pointvotenet.detection.detector import Detector
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.model.checkpoint import load_checkpoint
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sources import resolve
    from pointvotenet.training.train import train

    _, points, _, colors = _scan(1, 1500)
    write_cloud(PointCloud(points, colors), tmp_path / "mug_scan.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        objects = resolve(str(tmp_path / "mug_scan.ply"), units="m")
    config = SynthConfig(width=160, height=120, fx=143.0, fy=143.0, cx=80.0, cy=60.0, targets_per_scene=1, distractors=1)
    generate(tmp_path / "ds", objects, 2, 2, seed=0, config=config, progress=False)
    train(tmp_path / "ds", 1, tmp_path / "run", _tiny_config(1), seed=0, cache_dir=None, progress=False, log=lambda *_: None)
    ckpt = load_checkpoint(tmp_path / "run" / "best.pt")
    assert ckpt.model.surface_colors is not None and ckpt.model.diameter_m == pytest.approx(
        objects[0].info.diameter_m, rel=1e-6)
    frame = next(BopDataset(tmp_path / "ds").frames("train"))
    result = Detector(tmp_path / "run").detect_frame(frame)
    assert set(result.timings) >= {"features", "proposal"}
