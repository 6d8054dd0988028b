"""Ground sampling distance (Equation 1) and per-voxel coverage."""
