"""Shared fixtures: small simulated flights made once per test session (per xdist worker)."""

from __future__ import annotations

from pathlib import Path

import pytest

import tunnelreport  # noqa: F401 - first, so that its numba cache directory applies before a test imports numba


@pytest.fixture(scope="session")
def tiny_camera_log(tmp_path_factory) -> Path:
    """A 3 s simulated flight (right + front cameras at 5 Hz, 0.1 scale) for the measure and Rerun tests."""
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    p = tmp_path_factory.mktemp("tiny") / "measure_rerun_tiny.mcap"
    simulate_to_log(SimConfig(duration_s=3.0, image_scale=0.1, image_rate_hz=5.0, cameras=("right", "front")), p)
    return p
