"""`canopy battery-fit --work DIR --out FILE`: fly hover and cruise tests, fit the battery model to them."""

from __future__ import annotations

import argparse
from pathlib import Path

from canopy.errors import JobFailed, UsageError, check_output_dir, check_output_file
from canopy.options import positive_float, positive_floats

DEFAULT_SPEEDS = (0.5, 1.0, 1.5, 2.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "battery-fit",
        help="fly hover and cruise tests in simulation and fit the planner's battery model",
        description="Flies, with `canopy fly` in child processes and the true-pose estimator: a hover test "
        "(--hover S at 2 m) and one flight per speed limit along every alley of a 2 x 3 block (turns at the "
        "headlands, back to the takeoff point), each on a battery of --battery-wh. Reads each flight's "
        "summary.json (the charge used per phase) and flown.npz (the true ground speed), and fits the model "
        "`canopy plan` uses (sim/flight_models.py): power in level flight P = P_hover + k u^2, the ground "
        "speed the planner reaches under each limit, the time of turns, climb and landing. Writes FILE "
        "(JSON: the coefficients, every flight's command and how well the fit predicts it). Flights already "
        "in DIR with the same command are not flown again.",
    )
    p.add_argument("--work", type=Path, required=True, metavar="DIR", help="where the test flights go")
    p.add_argument(
        "--out", type=Path, required=True, metavar="FILE", help="the fit (e.g. configs/battery_fit.json)"
    )
    p.add_argument(
        "--speeds",
        type=positive_floats,
        default=DEFAULT_SPEEDS,
        metavar="V,V,...",
        help=f"speed limits of the cruise flights, m/s (default {','.join(map(str, DEFAULT_SPEEDS))})",
    )
    p.add_argument("--hover", type=positive_float, default=60.0, metavar="S", help="hover test length (60 s)")
    p.add_argument(
        "--battery-wh", type=positive_float, default=20.0, metavar="WH", help="test battery (default 20 Wh)"
    )
    p.add_argument("--height", type=positive_float, default=2.5, metavar="M", help="flight height (2.5 m)")
    p.set_defaults(func=main)


WORK = "WORK"


def in_work(command: str, work: Path) -> str:
    """`command` with the work directory named WORK: the fit records what was run, not where."""
    return command.replace(str(work), WORK)


def main(args: argparse.Namespace) -> int:
    check_output_dir(args.work, "--work")
    check_output_file(args.out, "--out")
    from actors.planner.rappids import PlannerConfig

    limit = PlannerConfig().max_speed_mps
    bad = [v for v in args.speeds if v > limit]
    if bad:
        raise UsageError(f"--speeds: {bad[0]:g} m/s is above the planner's limit of {limit:g} m/s")
    if len(set(args.speeds)) < 3:
        raise UsageError("--speeds: give at least 3 different speed limits")
    import numpy as np
    from tqdm import tqdm

    from actors.flight_manager.manager import ManagerConfig
    from canopy.sim_flight import FlightOptions, fly_in_child
    from sim import paths
    from sim.cameras import make_rig
    from sim.flight_controller import FcConfig
    from sim.flight_models import FitError, fit, flight_record
    from sim.orchard import Orchard
    from sim.orchard_gen import build_orchard

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    orchard_file = work / "orchard.npz"
    if not orchard_file.is_file():
        build_orchard(FlightOptions().layout, 0).save_npz(orchard_file)
    lanes = paths.alleys(Orchard.load_npz(orchard_file))
    home = (lanes[0].x0_m, lanes[0].y_m)
    route = paths.alley_route(lanes, args.height, 0.5, home)
    mission = paths.mission_from_path(route, make_rig("side_pair"), Orchard.load_npz(orchard_file))
    mission.origin_m = (home[0], home[1], 0.0)
    mission.save(work / "route.json")
    common = ["--estimator", "truth", "--orchard", str(orchard_file), "--battery-wh", f"{args.battery_wh:g}"]
    flights = [("hover", [*common, "--height", f"{args.height:g}", "--hover", f"{args.hover:g}"], None)]
    flights += [(f"cruise_{v:g}", [*common, "--mission", str(work / "route.json"), "--speed", f"{v:g}"], v)
                for v in args.speeds]  # fmt: skip
    records, commands = [], []
    for name, argv, _ in tqdm(flights, desc="test flights", unit="flight"):
        summary = fly_in_child(work / name, argv, work / f"{name}.log")
        if summary["collided"] or not (summary["mission_complete"] or name == "hover"):
            raise JobFailed(f"test flight {name} did not complete its mission; see {work / name}/paths.png")
        command = (work / name / "command.txt").read_text().strip()
        commands.append({"flight": name, "command": in_work(command, work)})
        with np.load(work / name / "flown.npz") as trail:
            flown = {k: trail[k] for k in ("t_ns", "position_m", "velocity_mps")}
        points = mission.waypoints_m if name != "hover" else np.zeros((1, 3))
        records.append(flight_record(name, summary, points, args.height, flown))
    speeds = ",".join(f"{v:g}" for v in args.speeds)
    source = {
        "command": in_work(
            f"canopy battery-fit --work {work} --out {args.out} --speeds {speeds} "
            f"--hover {args.hover:g} --battery-wh {args.battery_wh:g} --height {args.height:g}",
            work,
        ),
        "work": f"{WORK} in the commands: the --work directory, a scratch folder of the machine that fitted",
        "flights": commands,
        "note": "fitted from simulated flights' summaries and flown.npz; sim/battery.py is not read",
    }  # fmt: skip
    try:
        model = fit(records, ManagerConfig().takeoff_speed_mps, FcConfig().land_speed_mps, source)
    except FitError as exc:
        raise JobFailed(f"cannot fit: {exc}") from None
    model.save(args.out)
    for c in model.source["check"]:
        print(
            f"{c['flight']}: limit {c['limit_mps']:g} m/s, cruise {c['cruise_mps']:.2f} "
            f"(model {c['predicted_cruise_mps']:.2f}), {c['duration_s']:.1f} s "
            f"(model {c['predicted_duration_s']:.1f}), landed at {100 * c['landed_fraction']:.1f}% "
            f"(model {100 * c['predicted_landing_fraction']:.1f}%)"
        )
    k = model.speed_power_w_per_m2ps2
    print(f"hover {model.hover_power_w:.1f} W, + {k:.2f} W/(m/s)^2; wrote {args.out}")
    return 0
