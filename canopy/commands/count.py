"""`canopy count FLIGHT --out DIR`: the post-flight fruit count of a flight directory or MCAP log.

Runs the detector (unless the flight recorded detections), ByteTrack, COLMAP triangulation with the
recorded poses, DBSCAN and tree assignment; writes count.json, fruit.csv, landmarks.ply, model/
(COLMAP) and top_view.png. In simulation, a truth file (truth.json in the flight directory, or
--truth, as `canopy fly --record` and the demo write it) adds the fair score to count.json: the must and
either-way fruit and the band between them, per tree and in total, precision and recall in the world
frame and after aligning the trajectory, the cause of every error, and the fruit on each tree.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from actors.detector.factory import FLIGHT_UPSCALE, UPSCALE_RANGE
from canopy.errors import JobFailed, UsageError, check_output_dir
from canopy.options import finite_float, positive_float
from canopy.scoring import DEFAULT_DEPTH_OF_VIEW_M

CROWN_REACH_M = 5.0  # fruit hang at most this far (x, y) from their trunk


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "count",
        help="count fruit after a flight (detector, ByteTrack, COLMAP, DBSCAN, trees)",
        description=__doc__.split("\n\n", 1)[1]
        + " A flight directory holds flight.json (cameras, frames, odometry, trees), frames/ and optionally "
        "detections.json; see actors/reconstruction/flight_log.py.",
    )
    p.add_argument("flight", type=Path, metavar="FLIGHT_DIR_OR_LOG", help="flight directory or .mcap log")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--model", type=Path, help="detector ONNX model (default models/fruit.onnx)")
    p.add_argument(
        "--mission",
        type=Path,
        help="mission file (canopy.mission/1) for the tree positions (default: the mission the log "
        "recorded, if any); refused if it is not the flight's orchard",
    )
    p.add_argument("--truth", type=Path, help="simulation truth (truth.json) to score against")
    p.add_argument(
        "--depth-of-view",
        type=positive_float,
        metavar="M",
        help="the cameras' depth of view for scoring (default: the mission's, else "
        f"{DEFAULT_DEPTH_OF_VIEW_M:g} m, the simulated cameras')",
    )
    p.add_argument(
        "--fruit-radius-m",
        type=positive_float,
        help="typical fruit radius, the count's scale (default: the one the mission names, else 0.04 m)",
    )
    p.add_argument(
        "--conf",
        type=finite_float,
        help="detector confidence threshold (default: ByteTrack's low threshold, 0.1; weak boxes keep "
        "tracks alive)",
    )
    p.add_argument(
        "--upscale",
        type=finite_float,
        default=FLIGHT_UPSCALE,
        help=f"the detector sees each frame at this multiple of its size (default {FLIGHT_UPSCALE:g}: "
        "small fruit)",
    )
    p.add_argument(
        "--redetect", action="store_true", help="run the detector even if detections were recorded"
    )
    p.set_defaults(func=main)


def _flight(args: argparse.Namespace):
    """The options checked, and the flight loaded with the mission's trees."""
    from actors.mission import Mission, MissionError
    from actors.reconstruction.flight_data import TreeRef, other_orchard
    from actors.reconstruction.flight_log import FlightFormatError, load_flight

    if not args.flight.exists():
        raise UsageError(f"flight {args.flight} does not exist")
    if args.fruit_radius_m is not None and args.fruit_radius_m <= 0:
        raise UsageError(f"--fruit-radius-m must be > 0, got {args.fruit_radius_m}")
    if args.conf is not None and not 0 <= args.conf <= 1:
        raise UsageError(f"--conf must be in [0, 1], got {args.conf}")
    lo, hi = UPSCALE_RANGE
    if not lo <= args.upscale <= hi:
        raise UsageError(f"--upscale {args.upscale}: expected a factor in [{lo:g}, {hi:g}]")
    if args.depth_of_view is not None and not args.depth_of_view > 0:
        raise UsageError(f"--depth-of-view must be > 0 m, got {args.depth_of_view}")
    try:
        mission = Mission.load(args.mission) if args.mission else None
    except MissionError as exc:
        raise UsageError(f"--mission: {exc}") from None
    try:
        flight = load_flight(args.flight)  # with the trees it flew, when it recorded them
    except (FlightFormatError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if mission is not None:
        trees = TreeRef.from_mission(mission)
        reach = max(c.max_depth_m for c in mission.cameras) + CROWN_REACH_M
        why = other_orchard(flight.trees, trees, flight.odometry, reach)
        if why:
            raise UsageError(f"--mission {args.mission}: made for another orchard: {why}")
        flight.trees = trees
        flight.fruit_radius_m = mission.fruit_radius_m or flight.fruit_radius_m
    return flight, mission


def _truth(args: argparse.Namespace):
    """The simulation truth to score against (checked before counting), or None."""
    from actors.reconstruction.flight_log import FlightFormatError, load_flight_truth
    from canopy.scoring import scorable

    if args.truth is not None and not args.truth.is_file():
        raise UsageError(f"--truth {args.truth} does not exist")
    if args.truth is None and not args.flight.is_dir():
        return None
    try:
        truth = load_flight_truth(args.truth if args.truth else args.flight)
    except (FlightFormatError, AttributeError, KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
        option = "--truth" if args.truth else "the flight's truth.json"
        raise UsageError(f"{option}: not a truth file ({type(exc).__name__}: {exc})") from None
    if args.truth and truth is None:
        raise UsageError(f"--truth {args.truth} does not exist")
    why = None if truth is None else scorable(truth)
    if why:
        raise UsageError(f"--truth {args.truth or args.flight}: {why}")
    return truth


def _detector(args: argparse.Namespace, flight, config):
    """The detector to run on the frames, or None to count the recorded detections."""
    from actors.detector.factory import flight_detector
    from canopy.commands.detect import model_or_default

    if flight.detections is not None and not args.redetect and args.model is None:
        return None
    side = max((max(c.intrinsics.width, c.intrinsics.height) for c in flight.cameras.values()), default=640)
    conf = config.tracker.low_thresh if args.conf is None else args.conf
    try:
        detect = flight_detector(model_or_default(args.model), conf, side, args.upscale).detect
    except ValueError as exc:  # the options are checked before, so this is the model (ModelError)
        raise UsageError(f"--model: {exc}") from None
    flight.detections = None
    return detect


def _count(flight, config, detect, workdir: Path):
    """count_flight with a progress bar per stage."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from actors.reconstruction.count import CountError, count_flight

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, transient=True) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done)

        try:
            return count_flight(flight, config, detect, progress, workdir=workdir)
        except CountError as exc:
            raise JobFailed(str(exc)) from None


def main(args: argparse.Namespace) -> int:
    import pycolmap

    from actors.reconstruction.count import CountConfig
    from actors.reconstruction.outputs import write_outputs
    from canopy.scoring import band_line, depth_for, score_count

    if getattr(args, "verbose", 0) < 2:  # COLMAP's own log lines only with -vv
        pycolmap.logging.minloglevel = 2
    check_output_dir(args.out, "--out")
    flight, mission = _flight(args)
    truth = _truth(args)
    config = CountConfig(fruit_radius_m=args.fruit_radius_m)
    result = _count(flight, config, _detector(args, flight, config), args.out / "colmap")

    extra: dict = {"flight": str(args.flight)}
    if truth is not None:
        depth = depth_for(mission, args.depth_of_view)
        trees = [t.tree_id for t in flight.trees]
        extra["score"] = score_count(result, truth, depth, trees)
    paths = write_outputs(result, args.out, flight, extra)
    summary = json.loads(paths["count"].read_text())
    line = f"{summary['count']} fruit on {len(flight.trees)} trees from {summary['frames']} frames"
    left_out = sum(summary["stats"].get("landmarks_not_counted", {}).values())
    if left_out:
        line += f" ({left_out} landmarks shown too little to count)"
    print(line)
    if truth is not None:
        print(band_line(extra["score"]))
    print(f"wrote {args.out}/count.json, fruit.csv, landmarks.ply, model/, top_view.png")
    return 0
