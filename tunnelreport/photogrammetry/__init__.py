"""Photogrammetry (pycolmap): frames from flight logs, rig-aware reconstruction, drift removal, mosaics.

Stages (one module each): :mod:`.frames` (log -> synchronised frames), :mod:`.colmap` (database,
features, matching, triangulation, mapping), :mod:`.align` (pure maths: similarity, pairs, errors),
:mod:`.pipeline` (the ``reconstruct`` chain and its outputs), :mod:`.mosaic` (developed-view lining
mosaic), :mod:`.synthetic` (small textured flights for tests and benchmarks).
"""
