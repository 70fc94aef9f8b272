"""The CI flight scenario (see test_flight.py) with the visual-inertial estimator: the same safety checks,
and an ATE under 2% of the distance flown."""

import pytest
from flight_scenario import check, flight

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seed", [0, 1])
def test_vio_flight_with_an_obstacle(seed):
    summary = flight(seed, "vio")
    check(summary)
    assert summary["ate_rmse_m"] < 0.02 * summary["distance_m"]
