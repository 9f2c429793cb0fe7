"""What comes in and goes out: units (``units``), meshes (``mesh``), point clouds and depth
images (``cloud``, ``images``), BOP datasets (``bop``), meshes from scans (``scan``) and pose
results (``results``: BOP CSV and JSON)."""
