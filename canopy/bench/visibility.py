"""`canopy bench visibility`: segment tests per second of the whole analysis beside raw embree.

The baseline is embree's OCCLUDED query alone on exactly the segments the analysis tested, in the
same run, on the same thread pool; the analysis adds culling (k-d trees, frustum) and bookkeeping.
Then how the time grows with the orchard (1, 4, 16 trees) and with the number of poses.
"""

from __future__ import annotations

import time

from canopy.bench import BenchResult
from sim import paths
from sim.cameras import make_rig
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.visibility import ViewSet, VisibilityScene


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _orchard(n_trees: int, seed: int = 0):

    rows = 1 if n_trees == 1 else 2
    layout = OrchardLayout(rows=rows, trees_per_row=n_trees // rows, tree_spacing_m=5.0, row_spacing_m=10.0)
    return build_orchard(layout, seed)


def _views(orchard, step_m: float):

    rig = make_rig("side_pair")
    path = paths.through_canopy(orchard, step_m=step_m)
    return ViewSet.from_rig(path.camera_poses(rig), rig), path


def run(quick: bool = False) -> BenchResult:

    repeats = 2 if quick else 3
    n_main = 4 if quick else 10
    orchard = _orchard(n_main)
    t0 = time.perf_counter()
    scene = VisibilityScene(orchard)
    scene_s = time.perf_counter() - t0
    views, path = _views(orchard, 0.5 if quick else 0.1)
    result = scene.analyse(views)
    n = result.n_segments
    rays = scene.all_rays(views)  # the same segments, the same chunks
    assert sum(len(r) for r in rays) == n
    # interleaved, best of each: on a shared machine both see the same spells of load
    analysis_s = raw_s = float("inf")
    for _ in range(3 * repeats):
        analysis_s = min(analysis_s, _best(lambda: scene.analyse(views), 1))
        raw_s = min(raw_s, _best(lambda: scene._map(scene.occluded, rays), 1))
    figures = {
        "orchard_trees": n_main,
        "orchard_faces": orchard.n_faces,
        "orchard_fruit": orchard.n_fruit,
        "poses": views.n_poses,
        "cameras": views.n_cameras,
        "segments": n,
        "threads": scene.threads,
        "scene_build_s": round(scene_s, 3),
        "analysis_s": round(analysis_s, 4),
        "raw_embree_s": round(raw_s, 4),
        "analysis_rays_per_s": round(n / analysis_s),
        "raw_embree_rays_per_s": round(n / raw_s),
        "analysis_over_raw_time": round(analysis_s / raw_s, 3),
    }
    scene.close()

    scaling: dict[str, list[dict]] = {"trees": [], "poses": []}
    for trees in (1, 4) if quick else (1, 4, 16):
        o = orchard if trees == n_main else _orchard(trees)
        t0 = time.perf_counter()
        sc = VisibilityScene(o)
        build = time.perf_counter() - t0
        v, _ = _views(o, 0.5)
        res = sc.analyse(v)
        t = _best(lambda sc=sc, v=v: sc.analyse(v), repeats)
        sc.close()
        scaling["trees"].append(
            {
                "trees": trees,
                "faces": o.n_faces,
                "fruit": o.n_fruit,
                "poses": v.n_poses,
                "segments": res.n_segments,
                "scene_build_s": round(build, 3),
                "analysis_s": round(t, 4),
                "rays_per_s": round(res.n_segments / t) if t > 0 else None,
            }
        )
    sc = VisibilityScene(orchard)
    length = path.length_m()
    for poses in (25, 100, 400) if quick else (25, 100, 400, 1600):
        v, _ = _views(orchard, length / poses)
        res = sc.analyse(v)
        t = _best(lambda v=v: sc.analyse(v), repeats)
        scaling["poses"].append(
            {
                "poses": v.n_poses,
                "segments": res.n_segments,
                "analysis_s": round(t, 4),
                "s_per_pose": round(t / v.n_poses, 6),
            }  # fmt: skip
        )
    sc.close()
    figures["scaling"] = scaling

    rows = [
        ("orchard", f"{n_main} trees, {orchard.n_faces:,} triangles, {orchard.n_fruit} fruit", ""),
        ("views", f"{views.n_poses} poses x {views.n_cameras} cameras, {n:,} segments", ""),
        ("analysis", f"{figures['analysis_rays_per_s']:,} segments/s",
         f"raw embree {figures['raw_embree_rays_per_s']:,}/s"),
        ("analysis / raw time", f"{figures['analysis_over_raw_time']:.2f}x", "goal <= 2x"),
        ("scene build", f"{scene_s:.2f} s", f"{1e6 * scene_s / orchard.n_faces:.2f} us/triangle"),
    ]  # fmt: skip
    for s in scaling["trees"]:
        rows.append((f"{s['trees']} trees", f"{s['analysis_s'] * 1e3:.1f} ms, {s['segments']:,} segments",
                     f"build {s['scene_build_s']:.2f} s, {s['faces']:,} triangles"))  # fmt: skip
    for s in scaling["poses"]:
        rows.append(
            (f"{s['poses']} poses", f"{s['analysis_s'] * 1e3:.1f} ms", f"{s['s_per_pose'] * 1e6:.0f} us/pose")
        )
    return BenchResult(figures=figures, rows=rows)


__all__ = ["run"]
