"""The failure classifier on hand-built episodes, one per false-positive and false-negative kind."""

import numpy as np
import pytest

from emulator.plant.section import Zone
from trainer.failures import EpisodeRecord, Failure, classify, episode_failed, wilson_interval

M, B, O = Zone.MAIN, Zone.BACKUP, Zone.OUTSIDE


def record(has_fault, fault_step, zone, trip_step, primary_fail_step=None, cleared_step=-1, cleared_by=-1,
           deadline_step=None):
    zone = np.array([zone])
    trip = np.array([trip_step])
    pfs = np.full_like(trip, -1) if primary_fail_step is None else np.array([primary_fail_step])
    deadline = None if deadline_step is None else np.array([deadline_step])
    return EpisodeRecord(np.array([has_fault]), np.array([fault_step]), np.array([cleared_step]),
                         np.array([cleared_by]), zone, trip, pfs, deadline)


# relays: 0 = downstream primary, 1 = its upstream backup
CASES = [
    ("no fault, nobody trips", record(False, -1, [O, O], [-1, -1]), [Failure.OK, Failure.OK]),
    ("trip with no fault", record(False, -1, [O, O], [40, -1]), [Failure.FP_NO_FAULT, Failure.OK]),
    ("trip before inception", record(True, 50, [M, B], [40, -1]), [Failure.FP_NO_FAULT, Failure.OK]),
    ("primary clears, backup holds", record(True, 50, [M, B], [55, -1], cleared_step=55, cleared_by=0),
     [Failure.OK, Failure.OK]),
    ("primary misses", record(True, 50, [M, B], [-1, -1]), [Failure.FN_PRIMARY, Failure.OK]),
    ("backup trips before primary failed", record(True, 50, [M, B], [60, 58], cleared_step=58, cleared_by=1),
     [Failure.FP_NO_FAULT, Failure.FP_EARLY_BACKUP]),
    ("backup trips, primary never failed", record(True, 50, [M, B], [-1, 58], cleared_step=58, cleared_by=1),
     [Failure.OK, Failure.FP_EARLY_BACKUP]),
    ("primary breaker fails, backup clears", record(True, 50, [M, B], [55, 59], [-1, 55], 59, 1),
     [Failure.OK, Failure.OK]),
    ("primary breaker fails, backup misses", record(True, 50, [M, B], [55, -1], [-1, 55]),
     [Failure.OK, Failure.FN_BACKUP]),
    ("trip for a fault outside its regions", record(True, 50, [O, O], [-1, 52]),
     [Failure.OK, Failure.FP_OUTSIDE]),
    ("trip after another breaker cleared", record(True, 50, [M, B], [55, 70], cleared_step=55, cleared_by=0),
     [Failure.OK, Failure.FP_NO_FAULT]),
    # primary deadline 82 (inception 50 + 32): a primary that has not tripped by then has failed
    ("primary misses, backup clears after the deadline",
     record(True, 50, [M, B], [-1, 90], [-1, 82], 90, 1, deadline_step=82), [Failure.FN_PRIMARY, Failure.OK]),
    ("primary misses, backup misses", record(True, 50, [M, B], [-1, -1], [-1, 82], deadline_step=82),
     [Failure.FN_PRIMARY, Failure.FN_BACKUP]),
    ("backup trips before the deadline of a silent primary",
     record(True, 50, [M, B], [-1, 70], cleared_step=70, cleared_by=1, deadline_step=82),
     [Failure.OK, Failure.FP_EARLY_BACKUP]),
    ("late primary clears after the deadline, backup holds",
     record(True, 50, [M, B], [95, -1], [-1, 82], 95, 0, deadline_step=82), [Failure.OK, Failure.OK]),
]


@pytest.mark.parametrize("name, rec, expected", CASES, ids=[c[0] for c in CASES])
def test_classifier(name, rec, expected):
    kinds = classify(rec)
    assert [Failure(k) for k in kinds[0]] == expected
    assert episode_failed(kinds)[0] == any(e != Failure.OK for e in expected)


def test_failure_kinds_are_fp_or_fn():
    for f in Failure:
        assert f is Failure.OK or (f.false_positive != f.false_negative)


@pytest.mark.parametrize("k, n", [(0, 5000), (13, 5000), (50, 100), (1, 3)])
def test_wilson_against_scipy(k, n):
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(method="wilson")
    got = wilson_interval(k, n)
    assert got == pytest.approx((ci.low, ci.high), abs=1e-12)


def test_wilson_zero_failures_closed_form():
    z = 1.959963984540054
    assert wilson_interval(0, 5000)[1] == pytest.approx(z * z / (5000 + z * z), rel=1e-12)
