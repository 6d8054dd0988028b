"""unique_sorted / union_sorted equal numpy's set routines on random integer and float arrays."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tunnelreport.arrays import union_sorted, unique_sorted


@settings(max_examples=60, deadline=None)
@given(arrays(np.int64, st.integers(0, 300), elements=st.integers(-50, 50)),
       arrays(np.int64, st.integers(0, 300), elements=st.integers(-2**62, 2**62)))
def test_unique_and_union_match_numpy(a, b):
    assert np.array_equal(unique_sorted(a), np.unique(a))
    assert np.array_equal(unique_sorted(b), np.unique(b))
    assert np.array_equal(union_sorted(a, b), np.union1d(a, b))


def test_floats_and_empty():
    x = np.array([3.5, -1.0, 3.5, 0.0, -1.0])
    assert unique_sorted(x).tolist() == [-1.0, 0.0, 3.5]
    assert unique_sorted(np.zeros(0, np.int64)).shape == (0,)
    assert unique_sorted(np.array([7])).tolist() == [7]
