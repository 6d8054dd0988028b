"""Crack segmentation on the CrackForest dataset: pixel precision / recall / F1, 2 px tolerance.

Protocol of ``../shared/data/README.md``: tune on images 001-072 only, report on 073-118; counts are
summed over the split. Usage::

    .venv/bin/python benchmarks/cracks_crackforest.py [--method auto|classical|learned]
        [--split test|tune] [--data ../shared/data/crackforest] [--masks DIR] [--model X.onnx]

``--masks DIR`` scores masks already written (e.g. by ``tunnelreport detect --images``) instead of
running the detector. ``--model X.onnx`` scores another learned model; its thresholds are read from
``X.json`` beside it (as written by ``training/tune_crackforest.py --write-meta``). The last line
printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "crackforest"
SPLITS = {"tune": range(1, 73), "test": range(73, 119)}


def main() -> int:
    sys.path.insert(0, str(ROOT))
    from tunnelreport.defects.cracks import MODEL_PATH, Method, detect_cracks
    from tunnelreport.defects.scoring import DEFAULT_TOLERANCE_PX, tolerant_counts

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="auto", choices=[m.value for m in Method])
    ap.add_argument("--split", default="test", choices=sorted(SPLITS))
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--masks", type=Path, default=None, help="score these <stem>.png masks instead")
    ap.add_argument("--tol", type=float, default=DEFAULT_TOLERANCE_PX)
    ap.add_argument("--model", type=Path, default=MODEL_PATH, help="ONNX model (thresholds in the .json beside it)")
    a = ap.parse_args()
    if not (a.data / "images").is_dir():
        print(json.dumps({"error": f"no CrackForest data at {a.data}"}))
        return 2
    total = None
    used = None
    t0 = time.time()
    for i in SPLITS[a.split]:
        stem = f"{i:03d}"
        truth = cv2.imread(str(a.data / "masks" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
        if a.masks is not None:
            pred = cv2.imread(str(a.masks / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
            if pred is None:
                raise SystemExit(f"missing prediction {a.masks / (stem + '.png')}")
        else:
            res = detect_cracks(cv2.imread(str(a.data / "images" / f"{stem}.jpg")), method=a.method,
                               model_path=a.model)
            pred, used = res.mask, res.method.value
        c = tolerant_counts(pred, truth, a.tol)
        total = c if total is None else total + c
    out = {"dataset": "crackforest", "split": a.split, "images": len(SPLITS[a.split]), "tolerance_px": a.tol,
           "method": used if a.masks is None else f"masks:{a.masks}", "model": str(a.model), **total.as_dict(),
           "seconds": round(time.time() - t0, 1)}
    print(f"precision {out['precision']:.4f}  recall {out['recall']:.4f}  F1 {out['f1']:.4f}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
