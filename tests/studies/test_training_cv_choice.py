"""training_cv_choice: a scheme picked from the headline's fitted points alone, never from the held-out ones."""

import numpy as np
import pytest

from pkmcal.errormap import ErrorMap
from pkmcal.studies.evaluate import held_out_split, training_cv_choice

N, STEP = 13, 10.0
I, J = np.meshgrid(np.arange(N), np.arange(N), indexing="xy")
XY = np.column_stack([I.ravel(), J.ravel()]) * STEP - 60.0


def _map(values):
    n = len(values)
    return ErrorMap("z", np.column_stack([XY, np.zeros(n)]), np.asarray(values, float), np.zeros(n),
                    np.ones(n, dtype=int), np.zeros(n, dtype=int), np.full(n, "", dtype=object), {})


def test_the_choice_depends_on_the_fitted_points_only():
    x, y = XY[:, 0] / 60.0, XY[:, 1] / 60.0
    cubic_bed = 0.05 * x ** 3 - 0.03 * x * y * y + 0.02 * y      # exactly a cubic: cubic wins the k-fold
    emap = _map(cubic_bed)
    first = training_cv_choice(emap, ["bilinear", "cubic"])
    assert first["scheme"] == "cubic"
    assert first["n_train"] == held_out_split(emap)["train"].size
    # the held-out readings changed beyond recognition: the same scores, the same choice
    spoiled = cubic_bed.copy()
    rest = np.setdiff1d(np.arange(len(XY)), held_out_split(emap)["train"])
    spoiled[rest] = np.random.default_rng(0).normal(0.0, 5.0, rest.size)
    second = training_cv_choice(_map(spoiled), ["bilinear", "cubic"])
    assert second["scheme"] == "cubic"
    assert second["scores"] == pytest.approx(first["scores"])
