"""tunnelreport: offline toolkit for autonomous drone inspection of tunnel-like infrastructure."""

import os as _os

# numba's TBB layer needs a newer TBB than the wheels ship; OpenMP is what we measure with.
_os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")


# every file with jitted code (tests/test_mapping_kernels.py checks the list)
_JIT_SOURCES = ("control/kernels.py", "defects/kernels.py", "gsd/kernels.py", "localization/zcorrect.py",
                "mapping/kernels.py", "photogrammetry/align.py", "planner/reconstruction.py", "replay/kernels.py",
                "sim/kernels.py")


def _numba_cache_dir() -> str:
    """A numba cache directory keyed by the sources of every file with jitted code.

    numba invalidates a cached function when its own file changes, not when a jitted function it calls from
    another file does (planner/reconstruction.py's kernels compile in mapping/kernels.py's look-ups): after
    an update of mapping/kernels.py, the cached reconstruction kernel would keep the old hash function and
    find no block. Keying the whole cache by all these sources (read at import, ~1 ms) makes every change a
    fresh cache."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).parent
    h = hashlib.sha1()
    for rel in _JIT_SOURCES:
        try:
            h.update((here / rel).read_bytes())
        except OSError:
            pass
    base = Path(_os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "tunnelreport" / "numba" / h.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in _os.environ:
    _os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()

__version__ = "0.1.0"
