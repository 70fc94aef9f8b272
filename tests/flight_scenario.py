"""The CI flight scenario shared by the truth and VIO flight tests (split so they run on two workers)."""

import functools

from canopy.flight import FlightOptions, run_flight
from sim.orchard_gen import OrchardLayout

SHORT_ROW = dict(
    layout=OrchardLayout(rows=2, trees_per_row=2, tree_spacing_m=5.0, row_spacing_m=6.0),
    height_m=2.0,
    obstacles=1,
)


@functools.cache
def flight(seed: int, estimator: str) -> dict:
    return run_flight(FlightOptions(seed=seed, estimator=estimator, **SHORT_ROW))[0]


def check(summary):
    assert not summary["collided"], summary["world"].get("hit")
    assert summary["mission_complete"], summary["phases"]
    assert summary["within_time"], (summary["duration_s"], summary["nominal_duration_s"])
    assert summary["height_max_error_m"] is not None and summary["height_max_error_m"] < 1.0
    assert summary["min_clearance_m"] > 0.0
    assert len(summary["obstacles"]) == 1
