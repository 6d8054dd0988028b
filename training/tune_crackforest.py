"""Coordinate-descent tuning of the crack chain's thresholds on CrackForest 001-072 ONLY.

The test images 073-118 are never read here. Usage::

    .venv/bin/python training/tune_crackforest.py --method classical
    .venv/bin/python training/tune_crackforest.py --method learned

Prints the best parameters and their tuning-split F1 (2 px tolerance); copy them into the defaults
of ``tunnelreport/defects/cracks.py`` (classical) or ``models/crack_unet.json`` (learned).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tunnelreport.defects import cracks as C  # noqa: E402
from tunnelreport.defects.preprocess import to_gray  # noqa: E402
from tunnelreport.defects.scoring import score_split  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "crackforest"
TUNE = range(1, 73)  # never 073-118


def load():
    imgs = [to_gray(cv2.imread(str(DATA / "images" / f"{i:03d}.jpg"))) for i in TUNE]
    truths = [cv2.imread(str(DATA / "masks" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE) for i in TUNE]
    return imgs, truths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="classical", choices=["classical", "learned"])
    ap.add_argument("--model", type=Path, default=C.MODEL_PATH)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--write-meta", type=Path, default=None, help="learned: write the model's JSON here")
    ap.add_argument("--start", default="", help="JSON object of starting parameter values")
    ap.add_argument("--quick", default="", help="comma-separated keys to search (default: all)")
    a = ap.parse_args()
    imgs, truths = load()

    if a.method == "classical":
        grid = {"blackhat_sizes_px": [(5, 9), (7, 11), (7, 11, 15), (9, 15), (11,), (15,)],
                "smooth_sigma_px": [0.0, 0.7, 1.0, 1.5, 2.0],
                "hi_k": [2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0],
                "lo_k": [1.0, 1.5, 2.0, 2.5, 3.0],
                "min_length_px": [15.0, 20.0, 30.0, 40.0, 60.0],
                "max_fill": [0.05, 0.08, 0.12, 0.2, 0.3],
                "grow_px": [0, 1, 2], "line_length_px": [0, 9, 15, 21], "centreline_px": [-1, 0, 1, 2]}
        params = {"blackhat_sizes_px": (7, 11), "smooth_sigma_px": 1.5, "hi_k": 3.5, "lo_k": 1.0,
                  "min_length_px": 40.0, "max_fill": 0.12, "grow_px": 0, "line_length_px": 0,
                  "centreline_px": -1}

        @functools.lru_cache(maxsize=64)
        def responses(sizes, smooth, line):
            cp = C.ClassicalParams(blackhat_sizes_px=sizes, smooth_sigma_px=smooth, line_length_px=line)
            return [C.classical_response(g, cp) for g in imgs]

        def evaluate(p):
            resp = responses(p["blackhat_sizes_px"], p["smooth_sigma_px"], p["line_length_px"])
            shape = C.ShapeParams(min_length_px=p["min_length_px"], max_fill=p["max_fill"], grow_px=p["grow_px"],
                                  centreline_px=p["centreline_px"])
            hi = max(p["hi_k"], p["lo_k"])
            preds = [C.post_process(C.hysteresis(r, p["lo_k"], hi), r, hi, shape) for r in resp]
            return score_split(zip(preds, truths, strict=True))
    else:
        probs = [C.learned_probability(g, a.model) for g in imgs]
        pcls = [C.classical_probability(C.classical_response(g)) for g in imgs]
        grid = {"hi_prob": [0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9],
                "lo_prob": [0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6],
                "min_length_px": [0.0, 10.0, 20.0, 30.0, 45.0], "max_fill": [0.12, 0.25, 0.5, 1.0],
                "grow_px": [0, 1, 2], "centreline_px": [-1, 0, 1, 2], "classical_weight": [0.0, 0.2, 0.35, 0.5, 0.65]}
        # centre_support is held (not searched): CrackForest has no aggregate-pit chains, the false
        # cracks it is there for (models/crack_unet.json, centre_support_chosen_on)
        params = {"hi_prob": 0.6, "lo_prob": 0.6, "min_length_px": 45.0, "max_fill": 0.25, "grow_px": 0,
                  "centreline_px": -1, "classical_weight": 0.0, "centre_support": 0.15}

        def evaluate(p):
            shape = C.ShapeParams(min_length_px=p["min_length_px"], max_fill=p["max_fill"], grow_px=p["grow_px"],
                                  centreline_px=p["centreline_px"], centre_support=p["centre_support"])
            wc = p["classical_weight"]
            preds = []
            for pr, pc in zip(probs, pcls, strict=True):
                ev = (1 - wc) * pr + wc * pc
                preds.append(C.post_process(C.hysteresis(ev, min(p["lo_prob"], p["hi_prob"]), p["hi_prob"]), ev,
                                            p["hi_prob"], shape))
            return score_split(zip(preds, truths, strict=True))

    if a.quick:
        grid = {k: v for k, v in grid.items() if k in a.quick.split(",")}
    if a.start:
        params.update(json.loads(a.start))
    best = evaluate(params)
    print("start", json.dumps({k: v for k, v in params.items()}), best.as_dict(), flush=True)
    for _ in range(a.rounds):
        for key, values in grid.items():
            for v in values:
                trial = dict(params, **{key: v})
                c = evaluate(trial)
                if c.f1 > best.f1 + 1e-4:
                    best, params = c, trial
                    print(f"{key}={v}", best.as_dict(), flush=True)
    print(json.dumps({"method": a.method, "params": params, "tune_split": best.as_dict()}))
    if a.write_meta is not None and a.method == "learned":
        log_path = a.model.parent / "train_log.json"
        train = json.loads(log_path.read_text()) if log_path.exists() else {}
        meta = {"input_scale": 3.0, "thresholds": params,
                "thresholds_chosen_on": "CrackForest 001-072, 2 px tolerance (training/tune_crackforest.py)",
                "tune_split": best.as_dict(), "model_file": a.model.name,
                "training": {k: train.get(k) for k in ("seed", "n_train", "size", "params")},
                "epochs": train.get("epochs", [])}
        a.write_meta.write_text(json.dumps(meta, indent=2) + "\n")


_ = dataclasses
if __name__ == "__main__":
    main()
