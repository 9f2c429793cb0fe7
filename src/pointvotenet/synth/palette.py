"""The colours of an indoor room, for the clutter style's procedural things and its room.

Random RGB triples (every channel uniform) make a world of saturated colours, where greys,
blacks and whites are rare. Real desks and rooms are mostly such neutral colours (black
plastic, grey carpet, white paper), and some of their things share an object's colours. A
classifier that never sees a dark grey distractor learns "dark grey" as the dark object.
:func:`recolour` keeps a mesh's texture pattern (its bands, checks, grain) and paints it with
two colours from an :class:`IndoorPalette`; one of its kinds takes the colours of the
dataset's own objects, so that colour alone cannot tell an object from clutter.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from pointvotenet.io.mesh import Mesh

LUMA = np.array([0.299, 0.587, 0.114])


@dataclass
class IndoorPalette:
    """Shares of the colour kinds (they sum to 1) and their ranges.

    - ``neutral``: greys from near black to near white, tinted by at most ``tint``;
    - ``muted``: any hue at a saturation of ``muted_saturation``;
    - ``saturated``: every channel uniform in [0.03, 0.97] (the first clutter style's draw);
    - ``object_colour``: the colours of two random vertices of one of the dataset's objects.
    """

    neutral: float = 0.45
    muted: float = 0.25
    saturated: float = 0.15
    object_colour: float = 0.15
    tint: float = 0.05
    muted_saturation: tuple[float, float] = (0.1, 0.45)
    value: tuple[float, float] = (0.03, 0.95)

    def draw(self, rng: np.random.Generator, object_colours: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Two RGB colours in [0, 1] of one kind."""
        shares = np.array([self.neutral, self.muted, self.saturated, self.object_colour if object_colours else 0.0])
        kind = rng.choice(4, p=shares / shares.sum())
        if kind == 3:
            colours = object_colours[int(rng.integers(len(object_colours)))]
            return tuple(colours[rng.integers(len(colours), size=2)].astype(np.float64))
        return self._one(kind, rng), self._one(kind, rng)

    def _one(self, kind: int, rng: np.random.Generator) -> np.ndarray:
        if kind == 0:
            return np.clip(rng.uniform(*self.value) * rng.uniform(1 - self.tint, 1 + self.tint, 3), 0, 1)
        if kind == 1:
            return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*self.muted_saturation), rng.uniform(*self.value)))
        return rng.uniform(0.03, 0.97, 3)


def recolour(mesh: Mesh, rng: np.random.Generator, palette: IndoorPalette, object_colours: list[np.ndarray]) -> Mesh:
    """The mesh with its texture pattern kept and painted in two colours of the palette.

    The pattern is the vertex colours' luminance scaled to [0, 1] over the mesh (constant for a
    plain mesh, which then takes the first colour).
    """
    first, second = palette.draw(rng, object_colours)
    colours = mesh.vertex_colors if mesh.vertex_colors is not None else np.full((len(mesh.vertices), 3), 0.5)
    luma = colours @ LUMA
    spread = np.ptp(luma) if len(luma) else 0.0
    pattern = (luma - luma.min()) / spread if spread > 0.02 else np.zeros(len(luma))
    painted = first + pattern[:, None] * (np.asarray(second) - first)
    return Mesh(mesh.vertices, mesh.faces, np.clip(painted, 0, 1))
