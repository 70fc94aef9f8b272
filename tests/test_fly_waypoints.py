"""`canopy fly --mission` refuses waypoints it cannot fly: underground, too high, far away, in a trunk."""

import json

import numpy as np
import pytest

from canopy.cli import main
from canopy.sim_flight import FlightOptions, check_waypoints, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(FlightOptions(seed=0))


@pytest.fixture(scope="module")
def trunk(scene):
    return np.array(scene.mission.trees[0].trunk_m)


def test_the_default_mission_passes(scene):
    check_waypoints(scene.mission.waypoints_m, scene.orchard, FlightOptions())


@pytest.mark.parametrize(
    "bad, words",
    [
        ((2.0, 3.0, -1.0), "below the ground"),
        ((2.0, 3.0, 0.1), "below the ground"),
        ((2.0, 3.0, 300.0), "ceiling"),
        ((700.0, 3.0, 2.0), "outside the orchard"),
        ((2.0, -700.0, 2.0), "outside the orchard"),
        ("trunk", "trunk"),
    ],
)
def test_fly_refuses_a_bad_waypoint_naming_its_index(scene, trunk, tmp_path, capsys, bad, words):
    d = scene.mission.to_dict()
    point = [float(trunk[0]), float(trunk[1]), 0.8] if bad == "trunk" else list(bad)
    d["waypoints_m"][3] = point
    path = tmp_path / "m.json"
    path.write_text(json.dumps(d))
    code = main(["fly", "--out", str(tmp_path / "out"), "--estimator", "truth", "--mission", str(path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "waypoint 3" in err and words in err and "Traceback" not in err
    assert not (tmp_path / "out" / "summary.json").exists()
