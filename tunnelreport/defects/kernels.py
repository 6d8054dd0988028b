"""Numba kernels of the crack chain, each with a plain-numpy reference (compared in tests).

Zhang-Suen thinning (T. Y. Zhang, C. Y. Suen, "A fast parallel algorithm for thinning digital
patterns", CACM 27(3), 1984): OpenCV's own ``ximgproc.thinning`` lives in opencv-contrib, which is
not a project dependency.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _zhang_suen_kernel(img: np.ndarray) -> np.ndarray:
    h, w = img.shape
    a = np.zeros((h + 2, w + 2), np.uint8)
    a[1:-1, 1:-1] = img
    marks = np.zeros((h * w, 2), np.int64)
    changed = True
    while changed:
        changed = False
        for step in range(2):
            n = 0
            for y in range(1, h + 1):
                for x in range(1, w + 1):
                    if a[y, x] == 0:
                        continue
                    p2 = a[y - 1, x]
                    p3 = a[y - 1, x + 1]
                    p4 = a[y, x + 1]
                    p5 = a[y + 1, x + 1]
                    p6 = a[y + 1, x]
                    p7 = a[y + 1, x - 1]
                    p8 = a[y, x - 1]
                    p9 = a[y - 1, x - 1]
                    b = p2 + p3 + p4 + p5 + p6 + p7 + p8 + p9
                    if b < 2 or b > 6:
                        continue
                    t = ((p2 == 0 and p3 == 1) + (p3 == 0 and p4 == 1) + (p4 == 0 and p5 == 1)
                         + (p5 == 0 and p6 == 1) + (p6 == 0 and p7 == 1) + (p7 == 0 and p8 == 1)
                         + (p8 == 0 and p9 == 1) + (p9 == 0 and p2 == 1))
                    if t != 1:
                        continue
                    if step == 0:
                        if p2 * p4 * p6 != 0 or p4 * p6 * p8 != 0:
                            continue
                    else:
                        if p2 * p4 * p8 != 0 or p2 * p6 * p8 != 0:
                            continue
                    marks[n, 0] = y
                    marks[n, 1] = x
                    n += 1
            for i in range(n):
                a[marks[i, 0], marks[i, 1]] = 0
            if n > 0:
                changed = True
    return a[1:-1, 1:-1].copy()


def thin(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen skeleton of a binary mask.

    Parameters
    ----------
    mask : (H, W) array, non-zero = foreground.

    Returns
    -------
    (H, W) uint8, 1 on the one-pixel-wide skeleton.
    """
    return _zhang_suen_kernel((np.asarray(mask) != 0).astype(np.uint8))


def thin_reference(mask: np.ndarray) -> np.ndarray:
    """Vectorised numpy Zhang-Suen (same sub-iterations as :func:`thin`), for tests."""
    a = np.pad((np.asarray(mask) != 0).astype(np.uint8), 1)
    while True:
        changed = False
        for step in range(2):
            p2, p3, p4 = a[:-2, 1:-1], a[:-2, 2:], a[1:-1, 2:]
            p5, p6, p7 = a[2:, 2:], a[2:, 1:-1], a[2:, :-2]
            p8, p9 = a[1:-1, :-2], a[:-2, :-2]
            ring = [p2, p3, p4, p5, p6, p7, p8, p9, p2]
            b = sum(p.astype(np.int32) for p in ring[:8])
            t = sum(((ring[i] == 0) & (ring[i + 1] == 1)).astype(np.int32) for i in range(8))
            if step == 0:
                c = (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
            else:
                c = (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
            kill = (a[1:-1, 1:-1] == 1) & (b >= 2) & (b <= 6) & (t == 1) & c
            if kill.any():
                a[1:-1, 1:-1][kill] = 0
                changed = True
        if not changed:
            return a[1:-1, 1:-1].copy()
