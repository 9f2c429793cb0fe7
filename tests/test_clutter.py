"""The cluttered scene style and the structured-light sensor: targets placed, no interpenetration,
projector shadows on the right side, determinism, bad distractor folders."""
import numpy as np
import pytest
from conftest import box_mesh

from pointvotenet.errors import InputError, MeshError
from pointvotenet.geometry.transforms import apply, look_at, make_transform
from pointvotenet.io.bop import BopDataset
from pointvotenet.io.mesh import Mesh, sample_surface, write_mesh
from pointvotenet.synth import clutter, everyday
from pointvotenet.synth.generate import SynthConfig, generate
from pointvotenet.synth.render import Lighting, render
from pointvotenet.synth.scene import Placed
from pointvotenet.synth.sensor import StructuredLightModel, apply_structured_light
from pointvotenet.synth.shapes import box
from pointvotenet.synth.sources import builtin, distractors_from_dir

SMALL = dict(width=160, height=120, fx=143.0, fy=143.0, cx=80.0, cy=60.0)


def _clutter(tmp_path, name="ds", seed=0, items=(12, 16), targets=8, **kw):
    config = SynthConfig(**SMALL, style="clutter", sensor_kind="structured-light", targets_per_scene=targets,
                         clutter=clutter.ClutterConfig(items=items), **kw)
    generate(tmp_path / name, builtin(), 2, 2, seed=seed, split="test", config=config, progress=False)
    return BopDataset(tmp_path / name)


def test_every_target_is_placed_in_every_frame(tmp_path):
    ds = _clutter(tmp_path)
    frames = list(ds.frames("test"))
    assert len(frames) == 4
    for frame in frames:
        assert sorted(inst.obj_id for inst in frame.instances) == list(range(1, 9))


def test_a_target_that_cannot_be_placed_stops_with_an_error(tmp_path):
    config = SynthConfig(**SMALL, style="clutter", targets_per_scene=8,
                         clutter=clutter.ClutterConfig(table_size_m=((0.2, 0.2), (0.2, 0.2))))
    with pytest.raises(InputError, match="could not place target object"):
        generate(tmp_path / "ds", builtin(), 1, 1, seed=0, split="test", config=config, progress=False)
    assert not (tmp_path / "ds" / "test" / "000000" / "scene_gt.json").exists()


def _inside(mesh_world: Mesh, points: np.ndarray) -> np.ndarray:
    """Signed distance to a closed mesh, negative inside: odd crossings along most of 5 random rays."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh_world.vertices.astype(np.float32)), o3d.core.Tensor(mesh_world.faces.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    directions = np.random.default_rng(0).normal(size=(5, 3))
    votes = 0
    for d in directions / np.linalg.norm(directions, axis=1, keepdims=True):
        rays = np.hstack([points, np.broadcast_to(d, points.shape)]).astype(np.float32)
        votes = votes + scene.count_intersections(o3d.core.Tensor(rays)).numpy() % 2
    inside = votes >= 3
    inside &= np.all((points >= mesh_world.vertices.min(axis=0)) & (points <= mesh_world.vertices.max(axis=0)), axis=1)
    return np.where(inside, -distance, distance)


def test_piled_things_touch_but_do_not_interpenetrate():
    rng = np.random.default_rng(3)
    config = clutter.ClutterConfig()
    items = [clutter.Item(o.mesh, o.obj_id, o.stable_poses, required=True) for o in builtin()]
    items += [clutter.Item(everyday.KINDS[k](rng)) for k in sorted(everyday.KINDS) for _ in range(2)]
    field = clutter.HeightField((0.6, 0.5), config.cell_m)
    placed = clutter.pile(items, field, rng, config, np.zeros(2), 0.15)
    assert {p.obj_id for p in placed} >= set(range(1, 9)) and len(placed) >= 16
    world = [Mesh(apply(p.T_world_model, p.mesh.vertices), p.mesh.faces) for p in placed]
    samples = [sample_surface(m, 3000, rng)[0] for m in world]
    touching = 0
    for i, points in enumerate(samples):
        assert points[:, 2].min() > -1e-3  # nothing sinks into the table
        gaps = []
        for j, other in enumerate(world):
            if i != j:
                sdf = _inside(other, points)
                assert sdf.min() > -0.002, f"thing {i} enters thing {j} by {-sdf.min() * 1000:.1f} mm"
                gaps.append(np.abs(sdf).min())
        touching += min(gaps) < 0.006
    assert touching >= len(placed) // 2  # clutter, not things spread apart


def test_support_test_rejects_a_centre_of_mass_beyond_the_contacts():
    field = clutter.HeightField((0.2, 0.2), 0.004)
    points = sample_surface(box_mesh((0.04, 0.04, 0.04)), 4000, np.random.default_rng(0))[0]
    fp = clutter._footprint(points, field)
    z, cells, _ = clutter._drop(field, fp, np.zeros(2), 0.001)
    assert clutter._supported(field, fp, cells, z, np.zeros(2), 0.003, 0.001)
    assert not clutter._supported(field, fp, cells, z, np.array([0.05, 0.0]), 0.003, 0.001)


def _step_scene():
    """A 20 cm tall block on a floor, seen straight down from 0.8 m: a projector 7.5 cm off
    leaves a shadow 7.5 cm x 0.2 / 0.6 = 25 mm wide on the floor, 9 pixels."""
    floor = box((1.0, 1.0, 0.02), (0, 0, -0.01), subdivisions=1)
    block = box((0.1, 0.3, 0.2), (0, 0, 0.1), subdivisions=1)
    placed = [Placed(floor, np.eye(4)), Placed(block, np.eye(4))]
    T_world_cam = look_at(np.array([0.0, 0.0, 0.8]), np.zeros(3), up=(0.0, 1.0, 0.0))
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    return placed, T_world_cam, K


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_projector_shadow_falls_on_the_side_away_from_the_projector(side):
    placed, T_world_cam, K = _step_scene()
    projector = np.array([side * 0.075, 0.0, 0.0])
    rendering = render(placed, K, 160, 120, T_world_cam, Lighting(np.array([0.0, 0.0, 1.0])), projector)
    model = StructuredLightModel(noise_scale=(0.0, 0.0), hole_fraction=(0.0, 0.0), dark_albedo=(0.0, 0.0), edge_missing=0.0)
    depth, _ = apply_structured_light(rendering, 300.0, np.random.default_rng(0), model)
    row = 60
    near = np.nonzero(rendering.depth_m[row] < 0.7)[0]  # the block's top in this row
    left, right = near.min(), near.max()
    beyond_right = depth[row, right + 2: right + 12]
    beyond_left = depth[row, left - 12: left - 1]
    # Camera x is image u; a projector at +x lights the block's +x side and shadows the floor at -x.
    shadowed, lit = (beyond_left, beyond_right) if side > 0 else (beyond_right, beyond_left)
    assert (shadowed == 0).sum() >= 6
    assert (lit > 0).all()
    span = slice(left - 7, left - 1) if side > 0 else slice(right + 2, right + 8)
    assert not rendering.projector_visible[row, span].any()


def test_structured_light_smooths_and_quantises_but_keeps_flat_depth():
    placed, T_world_cam, K = _step_scene()
    rendering = render(placed, K, 160, 120, T_world_cam, Lighting(np.array([0.0, 0.0, 1.0])), np.array([0.075, 0, 0]))
    depth, rgb = apply_structured_light(rendering, 300.0, np.random.default_rng(1), StructuredLightModel(hole_fraction=(0.0, 0.0)))
    inner = (np.abs(np.arange(160) - 80) < 5)[None, :] & (np.abs(np.arange(120) - 60) < 20)[:, None]
    assert np.allclose(rendering.depth_m[inner], 0.6)
    assert np.all(np.abs(depth[inner] - 0.6) < 0.01)
    assert rgb.dtype == np.uint8 and rgb.shape == (120, 160, 3)


def test_cluttered_rendering_is_deterministic(tmp_path):
    a = _clutter(tmp_path, "a", seed=5, items=(10, 12), targets=3)
    b = _clutter(tmp_path, "b", seed=5, items=(10, 12), targets=3)
    for fa, fb in zip(a.frames("test"), b.frames("test"), strict=True):
        assert np.array_equal(fa.depth_m(), fb.depth_m())
        assert np.array_equal(fa.rgb(), fb.rgb())
        assert [i.obj_id for i in fa.instances] == [i.obj_id for i in fb.instances]
        for ia, ib in zip(fa.instances, fb.instances):
            assert np.allclose(ia.T_cam_model, ib.T_cam_model)


def test_user_distractors_folder_and_its_errors(tmp_path):
    good = tmp_path / "good"
    good.mkdir()
    write_mesh(box_mesh((0.1, 0.05, 0.05)), good / "brick.ply", units="mm")
    (good / "notes.txt").write_text("not a mesh")
    meshes = distractors_from_dir(good, units="mm")
    assert len(meshes) == 1 and meshes[0].diagonal == pytest.approx(np.linalg.norm([0.1, 0.05, 0.05]))
    with pytest.raises(MeshError, match="too big|a distractor must be"):
        distractors_from_dir(_big(tmp_path), units="m")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no mesh file"):
        distractors_from_dir(empty)
    with pytest.raises(InputError, match="not found"):
        distractors_from_dir(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")
    with pytest.raises(MeshError, match="bad.ply"):
        distractors_from_dir(broken)


def _big(tmp_path):
    folder = tmp_path / "big"
    folder.mkdir()
    write_mesh(box_mesh((1.0, 0.5, 0.5)), folder / "wardrobe.ply", units="m")
    return folder


def test_user_distractors_appear_unannotated(tmp_path):
    mesh = box_mesh((0.08, 0.08, 0.08), color=(0.1, 0.9, 0.1))
    config = SynthConfig(**SMALL, style="clutter", targets_per_scene=2, clutter=clutter.ClutterConfig(items=(12, 12)))
    generate(tmp_path / "ds", builtin()[:2], 1, 1, seed=0, split="test", config=config, progress=False,
             distractor_meshes=[mesh] * 4)
    frame = next(BopDataset(tmp_path / "ds").frames("test"))
    assert sorted(i.obj_id for i in frame.instances) == [1, 2]


def test_cli_synth_clutter_and_bad_distractor_folder(tmp_path):
    import subprocess
    import sys

    empty = tmp_path / "empty"
    empty.mkdir()
    cmd = [sys.executable, "-m", "pointvotenet.cli", "synth", str(tmp_path / "ds"), "--style", "clutter", "--scenes", "1",
           "--frames-per-scene", "1", "--width", "64", "--height", "48", "--fx", "60"]
    bad = subprocess.run(cmd + ["--distractors-dir", str(empty)], capture_output=True, text=True)
    assert bad.returncode == 1 and "holds no mesh file" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "ds").exists()
    bad = subprocess.run(cmd + ["--items", "10"], capture_output=True, text=True)
    assert bad.returncode != 0 and "--items" in bad.stderr and "Traceback" not in bad.stderr
    bad = subprocess.run(cmd[:-2] + ["--fx", "0"], capture_output=True, text=True)
    assert bad.returncode == 1 and "focal lengths (--fx) must be positive" in bad.stderr


def test_proposal_score_ranks_by_logit_where_float32_probabilities_tie():
    from pointvotenet.evaluation.add_recall import score_proposal

    model_points = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    T = make_transform(np.eye(3), [0.0, 0.0, 1.0])
    anchors = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [0.6, 0.0, 1.0], [0.0, 0.5, 1.0], [0.03, 0.0, 1.0]])
    logits = np.array([20.0, 25.0, 30.0, -3.0, 40.0])  # the last is near, not on the object
    s = score_proposal(anchors, logits, T, model_points, np.zeros(3), diameter=0.2)
    assert (s.anchors, s.on_object, s.far) == (5, 1, 3)
    assert s.far_above == pytest.approx(2 / 3)
    assert s.rank == 4  # behind 40, 30 and 25
    assert s.rank_float32 == (1, 4)  # 20, 25, 30 and 40 are all 1.0 in float32


def test_cast_shadow_darkens_the_floor_on_the_side_away_from_the_light():
    placed, T_world_cam, K = _step_scene()
    light = np.array([1.0, 0.0, 1.0])  # travelling towards camera +x (image right) and away from the camera
    plain = render(placed, K, 160, 120, T_world_cam, Lighting(light, ambient=0.3, diffuse=0.7))
    shaded = render(placed, K, 160, 120, T_world_cam, Lighting(light, ambient=0.3, diffuse=0.7, shadows=True))
    row = 60
    near = np.nonzero(plain.depth_m[row] < 0.7)[0]  # the block's top in this row
    left, right = near.min(), near.max()
    beyond_right, beyond_left = slice(right + 3, right + 12), slice(left - 12, left - 3)
    # The block, 20 cm tall under a light 45 degrees off, shadows 20 cm of floor on its right.
    assert np.all(shaded.rgb[row, beyond_right] < plain.rgb[row, beyond_right] - 0.1)
    assert np.allclose(shaded.rgb[row, beyond_left], plain.rgb[row, beyond_left])
    assert np.allclose(shaded.rgb[row, left + 2:right - 2], plain.rgb[row, left + 2:right - 2])  # the lit top


def test_infrared_reflectance_of_its_own_decides_the_dark_holes():
    placed, T_world_cam, K = _step_scene()
    placed[0].mesh = Mesh(placed[0].mesh.vertices, placed[0].mesh.faces, np.full((len(placed[0].mesh.vertices), 3), 0.02))
    model = StructuredLightModel(noise_scale=(0.0, 0.0), hole_fraction=(0.0, 0.0), dark_albedo=(0.05, 0.05), edge_missing=0.0)
    floor = (np.arange(160)[None, :] < 20) & np.ones((120, 1), bool)  # a strip of floor at the image's left
    dark, _ = apply_structured_light(render(placed, K, 160, 120, T_world_cam, Lighting(np.array([0.0, 0.0, 1.0]))), 300.0,
                                     np.random.default_rng(0), model)
    placed[0].ir_reflectance = 0.6  # a black surface that returns the projector's infrared
    own = render(placed, K, 160, 120, T_world_cam, Lighting(np.array([0.0, 0.0, 1.0])))
    kept, _ = apply_structured_light(own, 300.0, np.random.default_rng(0), model)
    assert np.all(dark[floor] == 0)
    assert np.all(kept[floor] > 0)
    assert np.isnan(own.ir_reflectance[60, 80]) and own.ir_reflectance[60, 5] == np.float32(0.6)


def test_indoor_palette_is_mostly_neutral_and_can_take_the_objects_colours():
    from colorsys import rgb_to_hsv

    from pointvotenet.synth.palette import IndoorPalette, recolour

    rng = np.random.default_rng(0)
    palette = IndoorPalette()
    drawn = np.array([c for _ in range(1000) for c in palette.draw(rng, [])])
    saturation = np.array([rgb_to_hsv(*c)[1] for c in drawn])
    uniform = np.array([rgb_to_hsv(*c)[1] for c in rng.uniform(0.03, 0.97, (2000, 3))])
    assert np.mean(saturation < 0.12) > 0.45 > 0.05 > np.mean(uniform < 0.12)
    object_colours = [np.array([[0.1, 0.1, 0.1], [0.9, 0.8, 0.1]])]
    only_objects = IndoorPalette(neutral=0.0, muted=0.0, saturated=0.0, object_colour=1.0)
    for colour in (c for _ in range(50) for c in only_objects.draw(rng, object_colours)):
        assert np.any(np.all(np.isclose(object_colours[0], colour), axis=1))
    # The texture's pattern survives: a two-tone mesh stays two-tone, darker where it was darker.
    mesh = box_mesh((0.1, 0.1, 0.1))
    two_tone = np.where(mesh.vertices[:, :1] > 0, 0.9, 0.1) * np.ones(3)
    painted = recolour(Mesh(mesh.vertices, mesh.faces, two_tone), rng, only_objects, object_colours).vertex_colors
    assert len(np.unique(painted.round(6), axis=0)) <= 2
    assert len(np.unique(painted[mesh.vertices[:, 0] > 0].round(6), axis=0)) == 1


def test_version_2_tables_have_legs_to_the_floor_and_version_1_keeps_its_room():
    config = clutter.ClutterConfig.of_version(2)
    size, backdrop, wall = clutter.table_and_room(np.random.default_rng(3), config)
    floor_z = backdrop[1].mesh.vertices[:, 2].max()
    legs = backdrop[2].mesh.vertices
    assert np.isclose(legs[:, 2].min(), floor_z) and np.isclose(legs[:, 2].max(), -0.03)
    assert np.all(np.abs(legs[:, :2]) <= np.asarray(size) / 2 + 1e-9)  # under the table
    first = clutter.ClutterConfig()
    _, old_backdrop, old_wall = clutter.table_and_room(np.random.default_rng(3), first)
    assert len(old_backdrop) == len(backdrop) - 1 and (old_wall is None) == (wall is None)
    assert np.array_equal(old_backdrop[0].mesh.vertex_colors, backdrop[0].mesh.vertex_colors)  # the same table top


def test_version_2_places_every_target_and_is_deterministic(tmp_path):
    frames = []
    for name in ("a", "b"):
        config = SynthConfig(**SMALL, style="clutter", sensor_kind="structured-light", targets_per_scene=8,
                             clutter=clutter.ClutterConfig.of_version(2, items=(12, 14)))
        generate(tmp_path / name, builtin(), 1, 1, seed=4, split="test", config=config, progress=False)
        frames.append(next(iter(BopDataset(tmp_path / name).frames("test"))))
    assert sorted(i.obj_id for i in frames[0].instances) == list(range(1, 9))
    assert np.array_equal(frames[0].depth_m(), frames[1].depth_m()) and np.array_equal(frames[0].rgb(), frames[1].rgb())
    with pytest.raises(InputError, match="clutter version"):
        clutter.ClutterConfig.of_version(3)
