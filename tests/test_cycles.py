"""The optional Cycles renderer: colour conversions, its errors, and (with bpy) one small frame."""
import sys

import numpy as np
import pytest

from pointvotenet.errors import InputError
from pointvotenet.synth.cycles import CyclesSettings, linear_to_srgb, render_colour, require_bpy, srgb_to_linear
from pointvotenet.synth.generate import SynthConfig


def test_srgb_and_linear_invert_each_other():
    colours = np.linspace(0.0, 1.0, 101)
    assert np.allclose(linear_to_srgb(srgb_to_linear(colours)), colours, atol=1e-6)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.214, abs=1e-3)


def test_an_unknown_renderer_and_a_missing_bpy_are_named(monkeypatch):
    with pytest.raises(InputError, match="unknown renderer"):
        SynthConfig(renderer="pbr").check()
    monkeypatch.setitem(sys.modules, "bpy", None)  # as if it were not installed
    with pytest.raises(InputError, match=r"bpy==5.0.1"):
        require_bpy()
    with pytest.raises(InputError, match="--renderer cycles needs"):
        SynthConfig(renderer="cycles").check()


def test_a_red_box_on_a_grey_table_lands_where_the_camera_projects_it():
    pytest.importorskip("bpy")
    from pointvotenet.geometry.transforms import apply, invert, look_at
    from pointvotenet.io.cloud import project
    from pointvotenet.synth.render import Lighting
    from pointvotenet.synth.scene import Placed
    from pointvotenet.synth.shapes import box, solid

    table = box((1.0, 1.0, 0.02), (0.0, 0.0, -0.01), solid((0.6, 0.6, 0.6)), subdivisions=1)
    cube = box((0.1, 0.1, 0.1), (0.15, 0.1, 0.05), solid((0.9, 0.1, 0.1)), subdivisions=1)
    width, height = 64, 48
    K = np.array([[60.0, 0.0, 30.0], [0.0, 62.0, 26.0], [0.0, 0.0, 1.0]])  # off-centre, non-square pixels
    T_world_cam = look_at(np.array([0.3, -0.6, 0.8]), np.zeros(3))
    light = Lighting(direction_cam=np.array([0.2, 0.5, 1.0]), ambient=0.4, diffuse=0.8)
    rgb = render_colour([Placed(table, np.eye(4)), Placed(cube, np.eye(4))], K, width, height, T_world_cam, light,
                        np.random.default_rng(0), CyclesSettings(samples=4, threads=1))
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    red = (rgb[..., 0] > 1.5 * rgb[..., 1]) & (rgb[..., 0] > 1.5 * rgb[..., 2])
    assert 10 < red.sum() < 0.5 * red.size
    u, v = project(apply(invert(T_world_cam), np.array([[0.15, 0.1, 0.05]])), K)[0]
    rows, cols = np.nonzero(red)
    assert abs(cols.mean() - u) < 3 and abs(rows.mean() - v) < 3  # not mirrored, not flipped
