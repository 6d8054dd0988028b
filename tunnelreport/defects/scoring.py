"""Tolerant pixel scoring of crack masks (the protocol of ``../shared/data/README.md``).

A predicted crack pixel is a true positive when a ground-truth crack pixel lies within ``tol_px``
(Euclidean) of it; a ground-truth pixel is found when a predicted pixel lies within ``tol_px`` of it.
Counts are summed over a whole split before precision, recall and F1 are formed (the DeepCrack
paper's 2 px protocol, Zou et al., IEEE TIP 2019).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

DEFAULT_TOLERANCE_PX = 2.0  # DeepCrack (Zou et al. 2019) and our data README


@dataclass(frozen=True)
class TolerantCounts:
    """Counts of one image or summed over a split.

    ``tp_pred``: predicted pixels with truth within tolerance; ``n_pred``: predicted pixels;
    ``tp_true``: truth pixels with a prediction within tolerance; ``n_true``: truth pixels.
    """

    tp_pred: int
    n_pred: int
    tp_true: int
    n_true: int

    def __add__(self, other: TolerantCounts) -> TolerantCounts:
        return TolerantCounts(self.tp_pred + other.tp_pred, self.n_pred + other.n_pred,
                              self.tp_true + other.tp_true, self.n_true + other.n_true)

    @property
    def precision(self) -> float:
        return self.tp_pred / self.n_pred if self.n_pred else 1.0

    @property
    def recall(self) -> float:
        return self.tp_true / self.n_true if self.n_true else 1.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2.0 * p * r / (p + r) if p + r > 0 else 0.0

    def as_dict(self) -> dict[str, float | int]:
        return {"precision": round(self.precision, 4), "recall": round(self.recall, 4),
                "f1": round(self.f1, 4), "tp_pred": self.tp_pred, "n_pred": self.n_pred,
                "tp_true": self.tp_true, "n_true": self.n_true}


def _within(mask: np.ndarray, tol_px: float) -> np.ndarray:
    """(H, W) bool: pixels whose Euclidean distance to a ``mask`` pixel is <= ``tol_px``."""
    from scipy.ndimage import distance_transform_edt

    if not mask.any():
        return np.zeros(mask.shape, bool)
    return distance_transform_edt(~mask) <= tol_px + 1e-9


def tolerant_counts(pred: np.ndarray, truth: np.ndarray, tol_px: float = DEFAULT_TOLERANCE_PX) -> TolerantCounts:
    """Tolerant counts for one image.

    Parameters
    ----------
    pred, truth : (H, W) arrays, non-zero = crack.
    tol_px : matching tolerance in pixels (Euclidean).
    """
    p = np.asarray(pred) != 0
    t = np.asarray(truth) != 0
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and truth {t.shape} differ in shape")
    return TolerantCounts(int((p & _within(t, tol_px)).sum()), int(p.sum()),
                          int((t & _within(p, tol_px)).sum()), int(t.sum()))


def score_split(pairs: Iterable[tuple[np.ndarray, np.ndarray]], tol_px: float = DEFAULT_TOLERANCE_PX) -> TolerantCounts:
    """Sum :func:`tolerant_counts` over ``(pred, truth)`` pairs."""
    total = TolerantCounts(0, 0, 0, 0)
    for pred, truth in pairs:
        total = total + tolerant_counts(pred, truth, tol_px)
    return total
