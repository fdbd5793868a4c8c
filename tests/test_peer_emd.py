"""bench.peer_emd's re-implementation of the peers' approxmatch EMD, on hand-computed values."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bench.peer_emd import PEER_LEVELS, approxmatch_emd
from trainer import emd as E


def test_schedule_is_the_peers_nine_levels():
    assert PEER_LEVELS == (-16384.0, -4096.0, -1024.0, -256.0, -64.0, -16.0, -4.0, -1.0, -0.25)


def test_one_flat_pass_spreads_every_mass_evenly():
    # level 0: every weight is 1, rows split their unit mass in halves, no column exceeds 1, so
    # P = 1/2 everywhere and the cost is half the sum of all distances, over N = 2.
    x = np.array([[0.0, 0, 0], [1, 0, 0]])
    y = np.array([[0.0, 0, 0], [0, 2, 0]])
    assert approxmatch_emd(x, y, levels=(0.0,)) == pytest.approx((0 + 2 + 1 + math.sqrt(5)) / 2 / 2)


def test_sharp_levels_find_the_matching_of_separated_points():
    # Points 0.01 apart from their partner and 1 from the others: the first level already
    # matches each to its partner (weights exp(-16384 * 1e-4) vs exp(-16384)).
    x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    y = x + [0.01, 0, 0]
    assert approxmatch_emd(x, y) == pytest.approx(0.01, rel=1e-6)
    assert approxmatch_emd(x, x) == pytest.approx(0.0, abs=1e-9)


def test_lies_above_the_exact_emd_on_random_clouds():
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, y = rng.uniform(-1, 1, (200, 3)), rng.uniform(-1, 1, (200, 3)) * 0.8
        assert approxmatch_emd(x, y) > E.emd_exact(x, y)
