"""Speed models against the visibility analysis and the motion field; the battery fit on a known answer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

try:  # tests/ as a package or as a plain directory on sys.path
    from tests.visibility_oracle import SceneBuilder
except ImportError:
    from visibility_oracle import SceneBuilder

from actors.messages import CameraIntrinsics
from sim import paths
from sim.block_plan import frame_mask, path_sightings
from sim.cameras import make_rig
from sim.flight_models import (
    QUARTER_TURN_RAD,
    BatteryModel,
    FitError,
    FlightRecord,
    blur_px,
    fit,
    frames_per_fruit,
)
from sim.orchard import PART_LEAF
from sim.render import CameraMotion, image_motion_px
from sim.visibility import VisibilityScene

TRUE = BatteryModel(
    hover_power_w=152.0,
    speed_power_w_per_m2ps2=0.8,
    ground_power_w=40.0,
    ground_s=2.05,
    takeoff_power_w=155.0,
    takeoff_speed_mps=0.6,
    landing_power_w=124.0,
    landing_speed_mps=0.7,
    landing_extra_s=2.9,
    speed_ratio=0.95,
    planner_ceiling_mps=1.3,
    ceiling_sharpness=4.0,
    turn_s=0.6,
    turn_s_per_mps=0.9,
)


def _open_scene(fruit_xyz, radius=0.04):
    """One fruit in the open (a leaf far away, so the occluder scene is not empty)."""
    b = SceneBuilder()
    b.add(np.array([[50.0, 50, 0], [50.1, 50, 0], [50, 50.1, 0]]), np.array([[0, 1, 2]]), PART_LEAF, 0)
    b.add_fruit(np.asarray(fruit_xyz, float), radius, 0, subdivisions=1)
    return b.build()


@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0])
def test_frames_per_fruit_is_what_the_analysis_counts_for_a_fruit_in_the_open(speed):
    """A side camera flown past a fruit 2 m abeam: frames with the fruit in view, at 15 Hz."""
    rate, r = 15.0, 2.0
    rig = make_rig("side_pair", rate_hz=rate)
    orchard = _open_scene((0.0, r, 2.0))
    step = 0.005
    pts, yaw = paths.sample_polyline(np.array([[-6.0, 0, 2.0], [6.0, 0, 2.0]]), step)
    path = paths.Path("line", pts, yaw, 2.0, step)
    with VisibilityScene(orchard, threads=1) as scene:
        s = path_sightings(scene, rig, path, 0.005)
    left = np.zeros(len(path), bool)
    left[s.pose] = True  # the fruit is on the left: only the left camera sees it
    expected = frames_per_fruit(speed, rate, r, rig.cameras[0].hfov_deg)
    counts = [int(left[frame_mask(len(path), step, speed / rate, ph)].sum()) for ph in (0.0, 0.3, 0.7)]
    assert all(abs(c - expected) <= 1.0 for c in counts), (counts, expected)
    assert np.mean(counts) == pytest.approx(expected, abs=0.5)


def test_blur_is_speed_times_exposure_times_focal_over_range_abeam():
    intr = CameraIntrinsics.from_fov(1280, 800, 90.0)
    for v, t, r in ((1.0, 0.005, 2.0), (3.0, 0.02, 1.2)):
        disp = image_motion_px(
            np.array([[0.0, 0.0, 1.0]]), np.array([r]), intr, CameraMotion([v, 0, 0], np.zeros(3), t)
        )
        assert np.hypot(*disp[0]) == pytest.approx(blur_px(v, t, r, intr.fx))
    # the planner's smear of a fruit abeam (over its diameter) is u T / (2 R), whatever the range
    radius, exposure = 0.04, 0.01
    orchard = _open_scene((0.0, 1.5, 2.0), radius)
    rig = make_rig("side_pair")
    pts, yaw = paths.sample_polyline(np.array([[-0.5, 0, 2.0], [0.5, 0, 2.0]]), 0.25)
    with VisibilityScene(orchard, threads=1) as scene:
        s = path_sightings(scene, rig, paths.Path("line", pts, yaw, 2.0, 0.25), exposure)
    abeam = s.smear[np.flatnonzero(np.isclose(pts[s.pose, 0], 0.0))]
    assert len(abeam) == 1
    assert abeam[0] == pytest.approx(exposure / (2 * radius), rel=1e-6)


def _records(model: BatteryModel) -> list[FlightRecord]:
    """Flights as the model says they go: a hover test and cruise flights on a route with turns."""

    def phase(name, start, t, power, sq=0.0):
        return {"phase": name, "start_s": start, "duration_s": t, "energy_wh": power * t / 3600.0,
                "mean_power_w": power, "mean_sq_speed_m2ps2": sq, "used_fraction": 0.0, "distance_m": 0.0,
                "mean_speed_mps": 0.0}  # fmt: skip

    h, length, turning = 2.5, 100.0, 6 * QUARTER_TURN_RAD
    out = []
    for limit in (None, 0.5, 1.0, 1.5, 2.0):
        t_climb = 1.875 * h / model.takeoff_speed_mps
        t_land = h / model.landing_speed_mps + model.landing_extra_s
        ground = model.ground_power_w
        ps = [phase("preflight", 0.0, 0.05, ground), phase("arming", 0.05, 2.0, ground),
              phase("takeoff", 2.05, t_climb, model.takeoff_power_w)]  # fmt: skip
        if limit is None:
            ps += [phase("paused", 2.05 + t_climb, 60.0, model.hover_power_w)]
            cruise = None
        else:
            u = model.ground_speed_mps(limit)
            ps += [
                phase(
                    "mission",
                    2.05 + t_climb,
                    model.mission_time_s(length, turning, limit),
                    model.power_w(u),
                    u * u,
                )
            ]
            cruise = u
        ps += [phase("landing", 0.0, t_land, model.landing_power_w)]
        out.append(FlightRecord(str(limit), limit, length, turning, h, cruise, ps, 20.0, 0.5))
    return out


def test_the_fit_recovers_a_known_model_from_its_own_flights():
    got = fit(_records(TRUE), TRUE.takeoff_speed_mps, TRUE.landing_speed_mps, {"command": "test"})
    for name in ("hover_power_w", "speed_power_w_per_m2ps2", "ground_power_w", "ground_s", "takeoff_power_w",
                 "landing_power_w", "landing_extra_s", "speed_ratio", "planner_ceiling_mps",
                 "ceiling_sharpness", "turn_s", "turn_s_per_mps"):  # fmt: skip
        assert getattr(got, name) == pytest.approx(getattr(TRUE, name), rel=1e-4, abs=1e-6), name
    assert got.source["command"] == "test" and len(got.source["check"]) == 4
    for c in got.source["check"]:
        assert c["predicted_duration_s"] == pytest.approx(c["duration_s"], rel=1e-6)


def test_the_fit_refuses_flights_it_cannot_fit_and_round_trips_its_file(tmp_path):
    rec = _records(TRUE)
    with pytest.raises(FitError, match="hover test"):
        fit(rec[1:], 0.6, 0.7)
    with pytest.raises(FitError, match="3 or more speed limits"):
        fit(rec[:3], 0.6, 0.7)
    back = BatteryModel.load(TRUE.save(tmp_path / "fit.json"))
    assert back == TRUE
    (tmp_path / "bad.json").write_text('{"schema": "canopy.battery_fit/1", "hover_power_w": "x"}')
    with pytest.raises(FitError, match="hover_power_w: expected a finite number"):
        BatteryModel.load(tmp_path / "bad.json")


def test_a_flight_budget_adds_its_phases():
    b = TRUE.flight(120.0, 4 * QUARTER_TURN_RAD, 3.0, 1.0, 15.0)
    u = TRUE.ground_speed_mps(1.0)
    assert u < 1.0 and TRUE.ground_speed_mps(10.0) < TRUE.planner_ceiling_mps
    mission_t = 120.0 / u + TRUE.turn_time_s(1.0) * 5
    assert b.phases["mission"][0] == pytest.approx(mission_t)
    assert b.energy_wh == pytest.approx(sum(e for _, e in b.phases.values()))
    assert b.landing_fraction == pytest.approx(1 - b.energy_wh / 15.0)


def test_a_fit_records_its_commands_without_the_machines_work_directory(tmp_path):
    from canopy.commands.battery_fit import in_work

    work = tmp_path / "fit"
    command = f"canopy fly --out {work}/hover --orchard {work}/orchard.npz --speed 1"
    assert in_work(command, work) == "canopy fly --out WORK/hover --orchard WORK/orchard.npz --speed 1"
    shipped = json.loads((Path(__file__).parents[1] / "configs" / "battery_fit.json").read_text())
    assert "/tmp" not in json.dumps(shipped["source"]) and "--work WORK" in shipped["source"]["command"]
