"""A mission names the orchard it was made for: `canopy fly` grows that orchard (or refuses an option that
contradicts it, or an old mission whose trees are not where the command line's orchard puts them), and
`canopy count` refuses a mission of another orchard instead of giving every fruit to the nearest trunk."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from actors.messages import Odometry
from actors.mission import Mission
from actors.recorder.mcap_writer import McapLogWriter
from canopy.cli import main
from canopy.commands.count import _flight
from canopy.commands.fly import check_mission_options
from canopy.sim_flight import FlightOptions, make_scene
from sim.orchard_gen import OrchardLayout
from sim.species import SPECIES
from sim.studies import (
    HeightsConfig,
    OrchardConfig,
    block_seed,
    build_block,
    heights_block,
    run_blocks,
    write_heights,
)

SMALL = {"height_m": 2.5, "trunk_height_m": 0.6, "leaf_density": 0.4, "fruit_count": 20}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A heights study's mission for a 2 x 2 block at 7.3 m x 7.6 m (the study's spacing), while `canopy
    fly` builds 2 x 3 trees at 5 m x 6 m by default."""
    layout = OrchardLayout(rows=2, trees_per_row=2, tree_spacing_m=7.3, row_spacing_m=7.6)
    cfg = HeightsConfig(
        orchard=OrchardConfig(layout, overrides=SMALL), seed=3, blocks=1, step_m=1.0, heights_m=(1.5, 2.0)
    )
    out = tmp_path_factory.mktemp("study")
    write_heights(out, cfg, run_blocks(heights_block, cfg, range(cfg.blocks)))
    return cfg, out / "mission.json"


def _trees(table) -> list[tuple[int, tuple[float, ...]]]:
    """(id, trunk x, y) of an orchard's, a mission's or a count's tree table."""
    trunk = lambda t: next(getattr(t, a) for a in ("trunk_xy", "trunk_m", "trunk_xy_m") if hasattr(t, a))  # noqa: E731
    return [(t.tree_id, tuple(np.round(trunk(t), 6))) for t in table]


def test_fly_grows_the_orchard_the_mission_was_made_for(study):
    cfg, path = study
    mission = Mission.load(path)
    assert mission.orchard["rows"] == 2 and mission.orchard["overrides"] == SMALL
    assert mission.fruit_radius_m == SPECIES["walnut"].fruit.radius_m  # the crop's size, for the count
    scene = make_scene(FlightOptions(mission=str(path)))
    block0 = build_block(cfg.orchard, block_seed(cfg.seed, 0))  # what the study planned on
    assert _trees(scene.orchard.trees) == _trees(block0.trees) == _trees(mission.trees)
    assert np.array_equal(scene.orchard.fruit_center, block0.fruit_center)


@pytest.mark.parametrize(
    "option, value",
    [("--rows", "3"), ("--trees-per-row", "3"), ("--species", "apple"), ("--height", "4"), ("--rig", "down")],
)
def test_fly_refuses_an_option_that_contradicts_the_mission(study, tmp_path, capsys, option, value):
    code = main(["fly", "--out", str(tmp_path / "f"), "--mission", str(study[1]), option, value])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"{option} {value}" in err and "contradicts --mission" in err and "Traceback" not in err
    assert not (tmp_path / "f" / "summary.json").exists()


def test_fly_takes_options_that_agree_with_the_mission(study, capsys):
    mission = Mission.load(study[1])
    args = argparse.Namespace(
        mission=study[1], species="Walnut", rows=2, trees_per_row=2, height=mission.height_m, rig=mission.rig
    )
    check_mission_options(args)
    assert "the mission's orchard: 2 rows x 2 trees of walnut" in capsys.readouterr().err


def _without_orchard(mission: Mission, path) -> str:
    d = mission.to_dict()
    d.pop("orchard")
    path.write_text(json.dumps(d))
    return str(path)


def test_an_old_mission_without_its_orchard_flies_only_where_its_trees_stand(study, tmp_path, capsys):
    # made for the study's block: the command line's orchard has other trees, so fly refuses it
    old = _without_orchard(Mission.load(study[1]), tmp_path / "old.json")
    code = main(["fly", "--out", str(tmp_path / "f"), "--mission", old, "--trees-per-row", "1"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "names no orchard" in err and f"--mission {old}: made for another orchard" in err
    assert not (tmp_path / "f" / "summary.json").exists()
    # made for the command line's orchard (fly's own mission, its record removed): flown through it
    layout = replace(FlightOptions().layout, trees_per_row=1)
    own = make_scene(FlightOptions(layout=layout)).mission
    assert own.orchard is not None  # fly's own missions name their orchard too
    scene = make_scene(FlightOptions(layout=layout, mission=_without_orchard(own, tmp_path / "own.json")))
    assert _trees(scene.orchard.trees) == _trees(own.trees)


def _log(path, mission: Mission | None, y_m: float) -> str:
    """A flight log as the recorder writes it: the mission it flew in its metadata (a simulated flight
    and the daemon both record it), and odometry along a row gap at y = y_m."""
    meta = {"mission": json.dumps(mission.to_dict())} if mission is not None else {}
    writer = McapLogWriter(path, chunk_s=0.5, metadata=meta)
    for k in range(20):
        stamp = (k + 1) * 100_000_000
        pos = np.array([0.5 * k, y_m, 2.0])
        writer.write(
            "/odometry", Odometry(stamp, pos, np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3)), stamp
        )
    writer.close()
    return str(path)


def _count_args(log, mission, out) -> argparse.Namespace:
    return argparse.Namespace(
        flight=Path(log),
        mission=mission,
        out=out,
        fruit_radius_m=0.04,
        conf=None,
        upscale=2.0,
        depth_of_view=None,
    )


def test_count_refuses_the_mission_of_another_orchard(study, tmp_path, capsys):
    fly_mission = make_scene(FlightOptions(layout=replace(FlightOptions().layout, trees_per_row=1))).mission
    flown = fly_mission.save(tmp_path / "flown.json")
    log = _log(tmp_path / "flight.mcap", fly_mission, y_m=3.0)
    code = main(["count", log, "--out", str(tmp_path / "c"), "--mission", str(study[1])])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"--mission {study[1]}: made for another orchard" in err and "Traceback" not in err
    assert not (tmp_path / "c" / "count.json").exists()
    # the flight's own mission passes, and without --mission the log's own trees are used
    for given in (flown, None):
        flight, _ = _flight(_count_args(tmp_path / "flight.mcap", given, tmp_path / "c"))
        assert _trees(flight.trees) == _trees(fly_mission.trees)


def test_count_refuses_a_mission_whose_trees_the_flight_never_came_near(study, tmp_path, capsys):
    """A log that recorded no mission: the flight's path is the only witness."""
    mission = Mission.load(study[1])
    log = _log(tmp_path / "flight.mcap", None, y_m=mission.trees[0].trunk_m[1] + 40.0)
    code = main(["count", log, "--out", str(tmp_path / "c"), "--mission", str(study[1])])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "made for another orchard: the flight never came within" in err
    near = _log(tmp_path / "near.mcap", None, y_m=mission.trees[0].trunk_m[1] + 3.8)
    flight, _ = _flight(_count_args(near, study[1], tmp_path / "c"))
    assert len(flight.trees) == 4


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("rows", "2", "orchard.rows: expected an integer >= 1"),
        ("species", [], "orchard.species: expected a list of preset names"),
        ("generator", "lsystem", "orchard.generator: expected one of weberpenn, helios"),
        ("overrides", {"leaf_colour": 1}, "orchard.overrides.leaf_colour: not a weberpenn override"),
        ("tree_spacing_m", -1.0, "tree_spacing_m must be > 0"),
        ("rows", 500, "more than 400 trees"),
    ],
)
def test_a_bad_orchard_in_a_mission_is_refused_naming_the_field(study, tmp_path, capsys, field, value, words):
    d = Mission.load(study[1]).to_dict()
    d["orchard"][field] = value
    (tmp_path / "m.json").write_text(json.dumps(d))
    code = main(["fly", "--out", str(tmp_path / "f"), "--mission", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err, err


def test_visibility_refuses_the_mission_of_another_orchard(study, tmp_path, capsys):
    cfg, path = study
    other = make_scene(FlightOptions()).orchard  # `canopy fly`'s default 2 x 3 trees at 5 m x 6 m
    other.save_npz(tmp_path / "other.npz")
    code = main(["visibility", "--orchard", str(tmp_path / "other.npz"), "--mission", str(path),
                 "--json", str(tmp_path / "v.json")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"--mission {path}: made for another orchard" in err and "Traceback" not in err
    assert not (tmp_path / "v.json").exists()
    build_block(cfg.orchard, block_seed(cfg.seed, 0)).save_npz(tmp_path / "own.npz")  # what it was made for
    code = main(["visibility", "--orchard", str(tmp_path / "own.npz"), "--mission", str(path),
                 "--json", str(tmp_path / "v.json")])  # fmt: skip
    assert code == 0 and (tmp_path / "v.json").exists()

