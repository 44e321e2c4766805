"""The single-history excitation (subjects.body._excitation_of_column) equals excitation_from_activation."""

from __future__ import annotations

import numpy as np

from subjects.body import _excitation_of_column, excitation_from_activation


def test_one_column_gives_the_columns_of_the_batched_excitation():
    rng = np.random.default_rng(5)
    for T in (1, 2, 3, 91, 546):
        for fs in (1e-3, 200.0, 2000.0):
            A = np.clip(rng.normal(0.3, 0.3, (T, 3)), 0.0, 1.0)
            ref = excitation_from_activation(A, fs, 0.015, 0.05)
            for c in range(3):
                for col in (A[:, c], np.ascontiguousarray(A[:, c])):
                    assert _excitation_of_column(col, fs, 0.015, 0.05).tobytes() == ref[:, c].tobytes()
