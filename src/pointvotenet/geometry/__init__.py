"""Geometry in metres, below everything that reads files: rigid transforms (``transforms``),
symmetries (``symmetry``), voxel grids (``voxel``), radius neighbourhoods (``neighbourhoods``),
the dominant plane (``plane``), normals and curvature (``features``) and the surface a camera
sees (``visibility``)."""
