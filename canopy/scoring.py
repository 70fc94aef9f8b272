"""Simulation only: a count scored against its flight's truth by the fair scorer, for count.json.

`canopy count --truth`, the demo and `canopy eval count` all score through `score_count`, so the `score`
section of count.json means the same wherever it was written. (Imports inside the functions: every
`canopy` command imports this module when it builds its parser.)
"""

from __future__ import annotations

DEFAULT_DEPTH_OF_VIEW_M = 5.0  # the simulated cameras' default depth of view (sim.cameras.Camera)


def scorable(truth) -> str | None:
    """Why `truth` cannot be scored (recorded before the renderer kept every fruit's visible share), or
    None when it can."""
    for ft in truth.frames:
        if ft.visible_ids is None or ft.visible_share is None or ft.disc_px is None or ft.range_m is None:
            return (
                f"its frame at {ft.stamp_ns} ns ({ft.camera}) has no visible shares: it was recorded before "
                "the renderer kept them; record the flight again"
            )
    return None


def depth_for(mission, default_m: float | None = None) -> float | dict[str, float]:
    """The cameras' depth of view for scoring: the mission's (by camera name, and by the name of the RGB
    stream a simulated flight records for it), else `default_m` (else the simulator's)."""
    if mission is not None:
        from actors.reconstruction.score import depth_of_view
        from canopy.sim_flight import RGB_STREAM

        depth = depth_of_view(mission)
        return {**depth, **{RGB_STREAM.format(name): d for name, d in depth.items()}}
    return float(default_m if default_m is not None else DEFAULT_DEPTH_OF_VIEW_M)


def score_count(result, truth, max_depth_m, tree_ids) -> dict:
    """The fair score of a `CountResult`: levels, band, world and aligned matching, each error's cause.

    The map is also scored after aligning the poses it was placed with (`result.odometry`: the flight's,
    corrected) to the truth's own. `tree_ids`: the mission's trees.
    """
    from actors.reconstruction.score import PipelineTrace, score_flight

    trace = PipelineTrace.from_count(result) if result.tracks else None
    return score_flight(
        result.fruit_xyz,
        result.fruit_tree,
        truth.frames,
        truth.table,
        max_depth_m,
        result.odometry,
        truth.odometry,
        trace,
        list(tree_ids),
    )


def must_fruit(truth, max_depth_m):
    """Rows of the truth's fruit table that must be counted (for plots)."""
    import numpy as np

    from actors.reconstruction.score import MUST, fruit_levels

    return np.flatnonzero(fruit_levels(truth.frames, truth.table, max_depth_m) == MUST)


def band_line(score: dict) -> str:
    """One line: the count against its band, and the aligned precision and recall."""
    must, either, n = score["must"], score["either_way"], score["count"]
    a = score["aligned"]
    return (
        f"must {must}, either way {either}: {n} is {'in' if score['in_band'] else 'outside'} the band "
        f"[{must}, {must + either}]; {score['trees_in_band']} of {score['trees']} trees in band; "
        f"aligned precision {a['precision']:.3f}, recall {a['recall']:.3f}"
    )
