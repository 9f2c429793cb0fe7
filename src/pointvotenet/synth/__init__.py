"""Synthetic BOP datasets: procedural objects, tabletop scenes, ray-cast RGB-D, a depth-sensor model."""
