"""F1 on CrackForest 073-118 (2 px tolerance), skipped when the evaluation data is absent.

The floors are the figures measured when each method was committed, minus 0.01 (see
tunnelreport/defects/models/README.md and the benchmark ``benchmarks/cracks_crackforest.py``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from tunnelreport.defects import cracks as C
from tunnelreport.defects.scoring import score_split

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "crackforest"
# Measured 2026-12-13: classical F1 0.7924 (P 0.849, R 0.743); learned (U-Net fused with the classical
# evidence, models/crack_unet.json) F1 0.8538 (P 0.866, R 0.842); 2026-12-23, with the centre-line support
# rule against chains of aggregate pits (crack_unet.json centre_support 0.15): F1 0.8489 (P 0.870, R 0.828).
FLOOR = {"classical": 0.7924 - 0.01, "learned": 0.8489 - 0.01}

pytestmark = pytest.mark.skipif(not (DATA / "images").is_dir(), reason="CrackForest data not present")


def _f1(method: str) -> float:
    pairs = []
    for i in range(73, 119):
        img = cv2.imread(str(DATA / "images" / f"{i:03d}.jpg"))
        truth = cv2.imread(str(DATA / "masks" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        pairs.append((C.detect_cracks(img, method=method).mask, truth))
    return score_split(pairs).f1


@pytest.mark.parametrize("method", ["classical", pytest.param("learned", marks=pytest.mark.slow)])
def test_crackforest_test_split_f1(method):
    if method == "learned" and not C.model_available():
        pytest.skip("no crack model file")
    assert _f1(method) >= FLOOR[method]
