"""Geometry: domains, voxel grids, shells, cube grids and sub-waypoints (NumPy and trimesh only)."""
