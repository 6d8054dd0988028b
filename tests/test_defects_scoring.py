"""Tolerant pixel scoring against hand-counted examples."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelreport.defects.scoring import TolerantCounts, score_split, tolerant_counts


def test_hand_made_example():
    truth = np.zeros((10, 20), np.uint8)
    truth[5, 2:12] = 255  # 10 true pixels, columns 2..11
    pred = np.zeros((10, 20), np.uint8)
    pred[7, 0:8] = 1  # 2 rows below: within 2 px for columns 0..8 -> columns 0, 1 are sqrt(5), sqrt(8) away
    pred[1, 15] = 1  # far away: FP
    c = tolerant_counts(pred, truth, 2.0)
    # Predicted: columns 2..7 at distance 2 (TP); column 1 at sqrt(5) > 2 and 0 at sqrt(8): FP; (1,15) FP.
    assert (c.tp_pred, c.n_pred) == (6, 9)
    # Truth found: columns 2..7 at distance 2 directly below; 8, 9 are sqrt(5), sqrt(8) from (7, 7): missed.
    assert (c.tp_true, c.n_true) == (6, 10)
    assert c.precision == pytest.approx(6 / 9)
    assert c.recall == pytest.approx(0.6)
    assert c.f1 == pytest.approx(2 * (6 / 9) * 0.6 / (6 / 9 + 0.6))


def test_tolerance_zero_is_exact_overlap():
    truth = np.zeros((5, 5), bool)
    truth[2, :] = True
    pred = np.zeros((5, 5), bool)
    pred[2, :3] = True
    pred[3, 4] = True
    c = tolerant_counts(pred, truth, 0.0)
    assert (c.tp_pred, c.n_pred, c.tp_true, c.n_true) == (3, 4, 3, 5)


def test_split_sums_counts_before_ratios():
    t = np.zeros((4, 4), bool)
    t[1, 1] = True
    a = tolerant_counts(t, t)  # perfect, 1 pixel
    empty = np.zeros((4, 4), bool)
    b = tolerant_counts(np.ones((4, 4), bool), empty)  # 16 false positives, no truth
    s = score_split([(t, t), (np.ones((4, 4), bool), empty)])
    assert s == a + b == TolerantCounts(1, 17, 1, 1)
    assert s.precision == pytest.approx(1 / 17) and s.recall == 1.0


def test_empty_prediction_and_truth():
    z = np.zeros((3, 3), bool)
    c = tolerant_counts(z, z)
    assert c.precision == 1.0 and c.recall == 1.0
    with pytest.raises(ValueError):
        tolerant_counts(np.zeros((3, 3)), np.zeros((3, 4)))


def test_flight_evaluation_ratios_are_none_when_there_is_nothing_to_count():
    """precision needs a detection, recall an observed ground-truth defect: 'recall 1.0' on a flight whose
    images saw no defect was a number that measured nothing."""
    from types import SimpleNamespace

    import numpy as np

    from tunnelreport.defects.pipeline import evaluate

    crack = SimpleNamespace(id=1, polyline_su=np.array([[1.0, 1.0], [1.2, 1.0], [1.4, 1.0]]), length_m=0.4,
                            width_mm=np.array([0.5]))
    gt = SimpleNamespace(cracks=[crack], inlets=[])
    ev = evaluate([], gt, lambda s, u: False)  # nothing detected, the crack not seen
    assert (ev["precision"], ev["recall"], ev["f1"], ev["gt_observed"]) == (None, None, None, 0)
    ev = evaluate([], gt, lambda s, u: True)  # seen but missed
    assert (ev["precision"], ev["recall"], ev["f1"], ev["gt_observed"]) == (None, 0.0, None, 1)


def test_flight_evaluation_with_true_locations_and_resolvable_cracks():
    """Drift moves a detection 0.5 m along from its crack: matched at its true-pose location, with the
    0.5 m reported as localisation error; a crack too thin for the GSD that saw it is observed but not resolvable."""
    from types import SimpleNamespace

    import numpy as np

    from tunnelreport.defects.pipeline import evaluate

    wide = SimpleNamespace(id=1, polyline_su=np.array([[1.0, 1.0], [1.2, 1.0], [1.4, 1.0]]), length_m=0.4,
                           width_mm=np.array([0.6, 0.9, 0.6]))
    thin = SimpleNamespace(id=2, polyline_su=np.array([[5.0, 1.0], [5.2, 1.0], [5.4, 1.0]]), length_m=0.4,
                           width_mm=np.array([0.2, 0.3, 0.2]))
    gt = SimpleNamespace(cracks=[wide, thin], inlets=[])
    det = SimpleNamespace(kind="crack", chainage_m=1.7, ring_m=1.0, length_mm=380.0, max_width_mm=0.8)
    seen = lambda s, u: 1.5  # noqa: E731 - every cell seen at 1.5 mm/px
    ev = evaluate([det], gt, lambda s, u: True, seen_gsd=seen)  # logged pose: 0.3 m off, no match
    assert (ev["true_positives"], ev["recall"], ev["located_with"]) == (0, 0.0, "logged poses")
    ev = evaluate([det], gt, lambda s, u: True, true_location=lambda d: (1.2, 1.02), seen_gsd=seen)
    assert (ev["true_positives"], ev["precision"], ev["recall"]) == (1, 1.0, 0.5)
    assert ev["localisation_error_m"] == {"n": 1, "median": pytest.approx(0.5004, abs=1e-3),
                                          "max": pytest.approx(0.5004, abs=1e-3)}
    # 0.3 mm at 1.5 mm/px is a fifth of a pixel: not resolvable; 0.9 mm is 0.6 px, 400 mm is 267 px
    assert (ev["gt_cracks_resolvable"], ev["recall_resolvable"]) == (1, 1.0)
    ev2 = evaluate([det], gt, lambda s, u: True, true_location=lambda d: (1.2, 1.02), seen_gsd=seen, max_gsd_mm=1.0)
    assert (ev2["gt_cracks_resolvable"], ev2["recall_resolvable"]) == (0, None)  # not sought at 1.5 mm/px
    assert ev["crack_length_error_mm"]["median"] == pytest.approx(-20.0)
    # off the lining with the true pose: the detection matches nothing but still counts as one
    ev = evaluate([det], gt, lambda s, u: True, true_location=lambda d: None)
    assert (ev["true_positives"], ev["precision"], ev["localisation_error_m"]["n"]) == (0, 0.0, 0)
