"""tunnelreport: offline toolkit for autonomous drone inspection of tunnel-like infrastructure."""

import os as _os

# numba's TBB layer needs a newer TBB than the wheels ship; OpenMP is what we measure with.
_os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

__version__ = "0.1.0"
