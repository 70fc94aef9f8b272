"""`canopy demo --out DIR`: the whole system in simulation, orchard to HTML report (see canopy/demo.py)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from canopy.errors import JobFailed, UsageError, check_output_dir
from canopy.options import (
    SEED_HELP,
    add_detector_arguments,
    add_foxglove_argument,
    announce_live,
    finite_float,
    seed_int,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole system in simulation: orchard, study, flight, count, HTML report",
        description="Build a small orchard, run a small heights study to choose the camera rig and the "
        "flight height, fly that mission in the simulator with every actor (rendered sensors, VIO, planner, "
        "controller, flight manager, MAVLink to the simulated flight controller), record it to "
        "DIR/flight.mcap, count the fruit from the log alone, and write DIR/summary.json, paths.png, "
        "landmarks.png, count_vs_truth.png, heights.png and report.html. Exits 1 if the flight collided or "
        "the count failed.",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--seed", type=seed_int, default=0, help=f"run seed ({SEED_HELP}): orchard, sensors, noise"
    )
    p.add_argument("--quick", action="store_true", help="tiny version for CI: one short row, low resolution")
    p.add_argument(
        "--mqtt", metavar="HOST:PORT", help="also publish the flight's telemetry to this MQTT broker"
    )
    add_foxglove_argument(p)
    p.add_argument("--vehicle-id", default="demo", help="vehicle id in the MQTT topics (default demo)")
    p.add_argument("--species", default="apple", help="walnut, orange, almond or apple (default apple)")
    add_detector_arguments(p)
    p.add_argument(
        "--conf",
        type=finite_float,
        help="detector confidence threshold (default: ByteTrack's low threshold, 0.1)",
    )
    p.add_argument(
        "--truth-estimator",
        action="store_true",
        help="fly on the simulator's true state instead of VIO (for planner-only runs)",
    )
    p.add_argument(
        "--record-stereo",
        action="store_true",
        help="record the stereo pair too, so that `canopy bench onboard DIR/flight.mcap` can replay the "
        "demo-sized flight (both RGB cameras, stereo, depth, IMU) into the onboard graph; about 1.6 MB "
        "more per second of flight",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    check_output_dir(args.out, "--out")
    from canopy.demo import DemoConfig, run_demo
    from canopy.scoring import band_line
    from sim.species import SPECIES

    if args.species not in SPECIES:
        raise UsageError(f"--species {args.species!r}: expected one of {', '.join(SPECIES)}")
    if args.conf is not None and not 0.0 <= args.conf <= 1.0:
        raise UsageError(f"--conf must be in [0, 1], got {args.conf}")
    if args.model is not None and not args.model.is_file():
        raise UsageError(f"--model {args.model} does not exist")
    if args.mqtt:
        from actors.telemetry.mqtt import parse_broker

        try:
            parse_broker(args.mqtt)
        except ValueError as exc:
            raise UsageError(f"--mqtt: {exc}") from None
    kw = dict(
        seed=args.seed,
        detector=args.detector,
        model=str(args.model) if args.model else None,
        conf_threshold=args.conf,
        mqtt=args.mqtt,
        foxglove=args.foxglove,
        vehicle_id=args.vehicle_id,
        estimator="truth" if args.truth_estimator else "vio",
        record_stereo=args.record_stereo,
    )
    announce_live(args.foxglove)
    cfg = DemoConfig.quick_config(**kw) if args.quick else DemoConfig(**kw)
    cfg = replace(cfg, layout=replace(cfg.layout, species=args.species))
    summary = run_demo(cfg, args.out)
    fl, ct = summary["flight"], summary["count"]
    t = summary["timings_s"]["total"]
    print(f"wrote {args.out}/report.html, summary.json and plots")
    print(f"took {t['wall_s']:.0f} s ({t['cpu_s']:.0f} s CPU)")
    if "error" not in ct:
        print(f"count {ct['count']} ({ct['detector']['kind']} detector): {band_line(ct['score'])}")
    if fl["collided"]:
        raise JobFailed("the flight collided (see paths.png and flight/summary.json)")
    if "error" in ct:
        raise JobFailed(f"counting failed: {ct['error']}")
    return 0
