"""The mission file: round trips, and refusals that name the JSON path of the bad field."""

import json

import numpy as np
import pytest

from actors.mission import SCHEMA, CameraSettings, Mission, MissionError, MissionTree


def _mission(**kw) -> Mission:
    cam = CameraSettings("front", 90.0, 65.0, 1280, 800, 5.0, tuple(tuple(r) for r in np.eye(4)))
    args = dict(
        waypoints_m=np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [2.0, 0.5, 2.0], [3.0, 1.0, 2.0]]),
        height_m=2.0,
        rig="front",
        cameras=[cam],
        trees=[MissionTree(0, 0, 0, (0.0, 1.0)), MissionTree(1, 0, 1, (5.0, 1.0))],
        origin_m=(0.0, 0.0, 0.0),
        yaw_rad=np.zeros(4),
        sample_step_m=1.0,
    )
    args.update(kw)
    return Mission(**args)


def test_round_trip_through_a_file(tmp_path):
    m = _mission(meta={"path": "row_line"})
    back = Mission.load(m.save(tmp_path / "m.json"))
    assert back.to_dict() == m.to_dict()
    assert back.waypoints_m.shape == (4, 3) and back.waypoints_m.dtype == float
    assert back.height_m == 2.0 and back.trees[1].trunk_m == (5.0, 1.0)
    assert json.loads((tmp_path / "m.json").read_text())["schema"] == SCHEMA


def _bad(mutate, match):
    d = _mission().to_dict()
    mutate(d)
    with pytest.raises(MissionError, match=match):
        Mission.from_dict(d)


def test_bad_waypoint_is_named():
    _bad(
        lambda d: d["waypoints_m"].__setitem__(3, [1.0, "x", 2.0]),
        r"^waypoints_m\[3\]: expected \[x, y, z\] numbers",
    )
    _bad(lambda d: d["waypoints_m"].__setitem__(1, [1.0, 2.0]), r"^waypoints_m\[1\]: expected \[x, y, z\]")
    _bad(lambda d: d.__setitem__("waypoints_m", []), r"^waypoints_m: expected at least one")


def test_schema_and_frame_are_checked():
    _bad(lambda d: d.__setitem__("schema", "canopy.mission/2"), r"^schema: expected 'canopy.mission/1'")
    _bad(lambda d: d.__setitem__("frame", "ned"), r"^frame: expected 'world'")
    _bad(lambda d: d.pop("height_m"), r"^height_m: missing")
    _bad(lambda d: d.__setitem__("heigth_m", 1.0), r"^heigth_m: unknown field")


def test_camera_and_tree_fields_are_checked():
    _bad(lambda d: d["cameras"][0].__setitem__("hfov_deg", 200), r"^cameras\[0\]\.hfov_deg: expected degrees")
    _bad(lambda d: d["cameras"][0].__setitem__("width", 12.5), r"^cameras\[0\]\.width: expected an integer")
    _bad(
        lambda d: d["cameras"][0]["body_from_camera"].__setitem__(0, [2, 0, 0, 0]),
        r"body_from_camera: expected a rigid",
    )
    _bad(lambda d: d["trees"][1].__setitem__("id", 0), r"^trees\[1\]\.id: tree id 0 appears twice")
    _bad(lambda d: d["trees"][0].pop("trunk_m"), r"^trees\[0\]\.trunk_m: missing")
    _bad(lambda d: d.__setitem__("yaw_rad", [0.0]), r"^yaw_rad: expected 4 numbers")
    _bad(
        lambda d: d["origin"].__setitem__("position_m", [0, 0]), r"^origin\.position_m: expected \[x, y, z\]"
    )
    _bad(lambda d: d.__setitem__("vehicle", "boat"), r"^vehicle: expected one of")


def test_bad_files_name_the_file_and_place(tmp_path):
    p = tmp_path / "m.json"
    p.write_text('{"schema": "canopy.mission/1",\n "frame": }')
    with pytest.raises(MissionError, match=r"m\.json: not JSON at line 2"):
        Mission.load(p)
    with pytest.raises(MissionError, match="cannot read"):
        Mission.load(tmp_path / "missing.json")
    d = _mission().to_dict()
    d["waypoints_m"][2] = None
    p.write_text(json.dumps(d))
    with pytest.raises(MissionError, match=r"m\.json: waypoints_m\[2\]"):
        Mission.load(p)


def test_constructing_an_invalid_mission_is_refused():
    with pytest.raises(MissionError, match="height_m"):
        _mission(height_m=float("nan"))


def test_planned_speed_and_camera_timing_round_trip_and_are_checked(tmp_path):
    cam = CameraSettings("left", 90.0, 65.0, 1280, 800, 5.0, tuple(tuple(r) for r in np.eye(4)), 15.0, 0.005)
    m = _mission(cameras=[cam], speed_mps=0.75)
    back = Mission.load(m.save(tmp_path / "m.json"))
    assert back.to_dict() == m.to_dict() and back.speed_mps == 0.75
    assert back.cameras[0].rate_hz == 15.0 and back.cameras[0].exposure_time_s == 0.005
    assert back.cruise_speed_mps(2.0) == 0.75 and back.cruise_speed_mps(0.5) == 0.5
    assert _mission().cruise_speed_mps(2.0) == 2.0  # no planned speed: the vehicle's limit
    _bad(lambda d: d.__setitem__("speed_mps", 0), r"^speed_mps: expected a number > 0")
    fruit = Mission.load(_mission(fruit_radius_m=0.035).save(tmp_path / "f.json"))
    assert fruit.fruit_radius_m == 0.035 and _mission().fruit_radius_m is None
    for bad in (0, -0.01, 0.6, float("nan"), float("inf")):
        _bad(lambda d, v=bad: d.__setitem__("fruit_radius_m", v), r"^fruit_radius_m: expected")
    _bad(lambda d: d.__setitem__("speed_mps", "fast"), r"^speed_mps: expected a finite number")
    _bad(lambda d: d["cameras"][0].__setitem__("rate_hz", -1), r"^cameras\[0\]\.rate_hz: expected frames")
    _bad(
        lambda d: d["cameras"][0].update(rate_hz=10.0, exposure_time_s=0.2),
        r"^cameras\[0\]\.exposure_time_s: expected seconds >= 0 and shorter than a frame",
    )
