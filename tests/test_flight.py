"""Whole simulated flights under the sim clock: every actor, MAVLink to the simulated flight controller.

Down a short row at the mission height with unknown obstacles on the planned path, a 0.25 m vehicle
radius: no collision, the last waypoint reached within 1.5 times the nominal duration, within 1 m of
the planned height where the way is clear, and the same trace digest twice for one seed. The VIO
flights are in test_flight_vio.py.
"""

import pytest
from flight_scenario import SHORT_ROW, check, flight

from canopy.sim_flight import FlightOptions, run_flight

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seed", range(10))
def test_truth_estimator_flight_with_an_obstacle(seed):
    check(flight(seed, "truth"))


def test_same_seed_same_trace_digest():
    again = run_flight(FlightOptions(seed=3, estimator="truth", **SHORT_ROW))[0]
    assert again["trace_digest"] == flight(3, "truth")["trace_digest"]
    assert again["messages"] == flight(3, "truth")["messages"] > 1000
