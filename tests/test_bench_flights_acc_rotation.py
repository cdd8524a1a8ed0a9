"""bench/flights_acc_rotation.py reads the flights bench's per-flight NEES and draws the same flights again."""
import os
import sys

import numpy as np

BENCH = os.path.join(os.path.dirname(__file__), "..", "bench")
sys.path.insert(0, BENCH)

import ekf_flights  # noqa: E402
import flights_acc_rotation  # noqa: E402


def test_it_reads_every_flight_of_the_shipped_results():
    nees = flights_acc_rotation.read_nees(os.path.join(BENCH, "results", "ekf_flights.txt"))
    assert sorted(nees) == [("handheld", i) for i in range(20)]
    assert nees[("handheld", 8)] == (32.1, 30.0) and nees[("handheld", 18)] == (7.2, 7.1)


def test_the_drawn_flight_is_the_bench_flight():
    """draw_flight is what run_flight filters: the same truth and accelerometer for the same seed and index,
    another for another index."""
    a = ekf_flights.draw_flight("handheld", 3, 0, 0.2, 0.05, 0.005, {}, 0.0)
    b = ekf_flights.draw_flight("handheld", 3, 0, 0.2, 0.05, 0.005, {}, 0.0)
    c = ekf_flights.draw_flight("handheld", 4, 0, 0.2, 0.05, 0.005, {}, 0.0)
    np.testing.assert_array_equal(a[1].meta["true_acc_matrix"], b[1].meta["true_acc_matrix"])
    np.testing.assert_array_equal(a[0].matrix, b[0].matrix)
    assert not np.array_equal(a[1].meta["true_acc_matrix"], c[1].meta["true_acc_matrix"])
