"""Geometry: SE(3) helpers and the parametric tunnel (centreline, cross-section, mesh)."""
