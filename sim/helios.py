"""Orchards grown by Helios (pyhelios3d, the `helios` extra), as the same `Orchard` our generator makes.

Two kinds of Helios tree:

* PlantArchitecture models that carry fruit (walnut, almond, apple, olive, pistachio): the plant is
  grown to `age_days`; its rank-0 internodes are our trunk, the other internodes, petioles and
  peduncles our branches, leaves and flowers our leaves, and every fruit object one fruit (centre and
  radius from its bounding box).
* Helios' Weber-Penn trees, which have no fruit (orange): trunk, branch and leaf primitives as Helios
  labels them, plus fruit hung by our rule (`sim.species.ORANGE.fruit`) below leaf centres.

Each tree is grown once per (model, age, build parameters, tree seed, pyhelios version) and cached as a
small npz under `~/.cache/canopy/helios` (or `$CANOPY_CACHE/helios`); orchards are assembled from the
cached trees in numpy. Helios is run with OMP_NUM_THREADS=1 (6x faster on a busy 2-core machine).
Helios leaves are alpha-masked textures (about 2/3 opaque); here every leaf triangle is solid, so
visibility over-occludes a little; `meta["leaf_solid_fraction"]` records Helios' mean solid fraction.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime import derive_rng
from sim.orchard import PART_BRANCH, PART_FRUIT, PART_LEAF, PART_TRUNK, Orchard
from sim.orchard_gen import OrchardLayout, TreeWithFruit, lay_out, unit_sphere
from sim.species import ORANGE, FruitRule, place_fruit

CACHE_VERSION = 1
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HeliosModel:
    """How to grow one species in Helios."""

    kind: str  # "plantarchitecture" or "weberpenn"
    label: str  # Helios model name ("walnut") or Weber-Penn tree label ("Orange")
    age_days: float = 0.0  # PlantArchitecture: plant age at build, days
    scale: float = 1.0  # Weber-Penn: Helios' scale factor (1 = the library's size)
    fruit: FruitRule | None = None  # Weber-Penn: our fruit rule
    build_parameters: dict = field(default_factory=dict)  # PlantArchitecture overrides
    trunk_param: bool = True  # the model accepts `trunk_height`


HELIOS_MODELS: dict[str, HeliosModel] = {
    # ages: a mature, fruiting tree; the walnut at 1500 d is about 5 m tall with ~150 fruit (14-40 s).
    # Helios runs a phenology: at some ages a tree is dormant, leafless and without fruit (walnut at
    # 400-500 d, almond at 1500 d); build_helios_tree logs a warning when a model tree has no fruit.
    "walnut": HeliosModel("plantarchitecture", "walnut", age_days=1500),
    "almond": HeliosModel("plantarchitecture", "almond", age_days=1000),
    "apple": HeliosModel("plantarchitecture", "apple", age_days=1000),
    "olive": HeliosModel("plantarchitecture", "olive", age_days=1000, trunk_param=False),
    "pistachio": HeliosModel("plantarchitecture", "pistachio", age_days=1000),
    # Helios' Orange is 10 units tall at scale 1; 0.4 makes the 4 m tree of our orange preset
    "orange": HeliosModel("weberpenn", "Orange", scale=0.4, fruit=ORANGE.fruit),
}


def cache_dir() -> Path:
    root = os.environ.get("CANOPY_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "canopy"
    return base / "helios"


def _helios():
    """Import pyhelios single-threaded (OpenMP reads OMP_NUM_THREADS when the library loads)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import pyhelios

    return pyhelios


@contextlib.contextmanager
def _quiet_stdout():
    """Helios' C++ code prints progress to file descriptor 1; keep it off our console."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _triangles(ctx, uuids: list[int]) -> np.ndarray:
    """(T, 3, 3) triangles of the primitives (patches are split into two)."""
    if not uuids:
        return np.zeros((0, 3, 3))
    flat, off = ctx.getPrimitiveVertices(list(uuids))
    off = np.asarray(off, dtype=np.int64)
    n = np.diff(off) // 3  # vertices per primitive
    verts = np.asarray(flat, dtype=np.float64).reshape(-1, 3)
    start = off[:-1] // 3
    out = []
    for k in np.unique(n):  # fan-triangulate each polygon size in one batch
        sel = start[n == k]
        for j in range(1, k - 1):
            out.append(np.stack([verts[sel], verts[sel + j], verts[sel + j + 1]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def _leaf_sites(vertex_data) -> np.ndarray:
    """Per leaf primitive: its centre in x, y at its lowest z (where a fruit may hang below it)."""
    if vertex_data is None:
        return np.zeros((0, 3))
    flat, off = vertex_data
    off = np.asarray(off, dtype=np.int64) // 3
    verts = np.asarray(flat, dtype=np.float64).reshape(-1, 3)
    n = np.diff(off)
    idx = np.repeat(np.arange(len(n)), n)
    cnt = np.maximum(n, 1)[:, None]
    centre = np.zeros((len(n), 3))
    np.add.at(centre, idx, verts)
    centre /= cnt
    low = np.full(len(n), np.inf)
    np.minimum.at(low, idx, verts[:, 2])
    return np.column_stack([centre[:, :2], low])


def _pack(groups: list[tuple[np.ndarray, int, int]]) -> dict[str, np.ndarray]:
    """[(triangles, part, fruit_local)] -> unindexed mesh arrays."""
    tris = [g[0] for g in groups if len(g[0])]
    tri = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    part = np.concatenate([np.full(len(g[0]), g[1], np.int8) for g in groups])
    fruit = np.concatenate([np.full(len(g[0]), g[2], np.int32) for g in groups])
    return {
        "vertices": tri.reshape(-1, 3),
        "faces": np.arange(3 * len(tri), dtype=np.int64).reshape(-1, 3),
        "face_part": part,
        "face_fruit_local": fruit,
    }


def _grow_plantarchitecture(
    model: HeliosModel, seed: int, age_days: float, params: dict
) -> dict[str, np.ndarray]:
    ph = _helios()
    from pyhelios.types import vec3

    ctx = ph.Context()
    ctx.seedRandomGenerator(int(seed))
    pa = ph.PlantArchitecture(ctx)
    try:
        pa.disableMessages()
        pa.optionalOutputObjectData(["rank"])
        pa.loadPlantModelFromLibrary(model.label)
        pid = pa.buildPlantInstanceFromLibrary(
            vec3(0, 0, 0), float(age_days), build_parameters=params or None
        )
        fruit_objs = list(pa.getPlantFruitObjectIDs(pid))
        leaf = set(pa.getAllLeafUUIDs()) | set(pa.getAllFlowerUUIDs())
        wood = set(pa.getAllInternodeUUIDs()) | set(pa.getAllPetioleUUIDs()) | set(pa.getAllPeduncleUUIDs())
        objs = list(pa.getAllPlantObjectIDs(pid))
        tubes = [o for o in objs if ctx.getObjectType(o) == 2 and ctx.doesObjectDataExist(o, "rank")]
        ranks = np.asarray(ctx.getObjectDataArray(tubes, "rank")) if tubes else np.zeros(0)
        trunk = set(ctx.getObjectPrimitiveUUIDs([o for o, r in zip(tubes, ranks) if r == 0])) & wood
        all_uuids = set(pa.getAllPlantUUIDs(pid))
        groups = [
            (_triangles(ctx, sorted(trunk)), PART_TRUNK, -1),
            (_triangles(ctx, sorted((wood - trunk) & all_uuids)), PART_BRANCH, -1),
            (_triangles(ctx, sorted(leaf & all_uuids)), PART_LEAF, -1),
        ]
        centres, radii = [], []
        for obj in fruit_objs:
            tri = _triangles(ctx, list(ctx.getObjectPrimitiveUUIDs(obj)))
            if not len(tri):
                continue
            pts = tri.reshape(-1, 3)
            centre = 0.5 * (pts.min(0) + pts.max(0))
            centres.append(centre)
            radii.append(float(np.mean(np.linalg.norm(pts - centre, axis=1))))  # Helios fruit: near-spheres
            groups.append((tri, PART_FRUIT, len(radii) - 1))
        leaf_list = sorted(leaf & all_uuids)
        solid = float(np.mean(ctx.getPrimitiveSolidFraction(leaf_list))) if leaf_list else 1.0
    finally:
        del pa
        del ctx
    out = _pack(groups)
    out["fruit_center"] = np.asarray(centres, float).reshape(-1, 3)
    out["fruit_radius"] = np.asarray(radii, float)
    out["leaf_solid_fraction"] = np.array(solid)
    return out


def _grow_weberpenn(model: HeliosModel, seed: int) -> dict[str, np.ndarray]:
    ph = _helios()
    from pyhelios.types import vec3

    ctx = ph.Context()
    wpt = ph.WeberPennTree(ctx)
    try:
        wpt.seedRandomGenerator(int(seed) & 0xFFFFFFFF)
        tid = wpt.buildTree(model.label, vec3(0, 0, 0), model.scale)
        groups = [
            (_triangles(ctx, list(wpt.getTrunkUUIDs(tid))), PART_TRUNK, -1),
            (_triangles(ctx, list(wpt.getBranchUUIDs(tid))), PART_BRANCH, -1),
        ]
        leaf_uuids = list(wpt.getLeafUUIDs(tid))
        leaves = _triangles(ctx, leaf_uuids)
        ctx_data = ctx.getPrimitiveVertices(leaf_uuids) if leaf_uuids else None
        groups.append((leaves, PART_LEAF, -1))
        solid = float(np.mean(ctx.getPrimitiveSolidFraction(leaf_uuids))) if leaf_uuids else 1.0
    finally:
        del wpt
        del ctx
    # fruit by our rule, hung below leaf centres (below the whole leaf, so it does not cut it)
    rng = np.random.default_rng(int(seed))
    sites = _leaf_sites(ctx_data)
    wood = np.concatenate([g[0].reshape(-1, 3) for g in groups[:2] if len(g[0])] or [np.zeros((0, 3))])
    top = float(max(wood[:, 2].max() if len(wood) else 0.0, sites[:, 2].max() if len(sites) else 0.0))
    base = float(np.percentile(sites[:, 2], 2)) if len(sites) else 0.0
    centres, radii = place_fruit(sites, model.fruit or ORANGE.fruit, rng, base, top)
    sv, sf = unit_sphere(1)
    for k in range(len(radii)):
        groups.append((centres[k] + radii[k] * sv[sf], PART_FRUIT, k))
    out = _pack(groups)
    out["fruit_center"] = centres.reshape(-1, 3)
    out["fruit_radius"] = radii
    out["leaf_solid_fraction"] = np.array(solid)
    return out


def tree_cache_key(species: str, seed: int, age_days: float | None, params: dict) -> tuple[str, dict]:
    model = HELIOS_MODELS[species]
    import importlib.metadata

    try:
        version = importlib.metadata.version("pyhelios3d")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    desc = {
        "cache_version": CACHE_VERSION,
        "pyhelios3d": version,
        "kind": model.kind,
        "label": model.label,
        "age_days": float(age_days if age_days is not None else model.age_days)
        if model.kind != "weberpenn"
        else 0,
        "scale": model.scale,
        "params": {k: params[k] for k in sorted(params)},
        "fruit": repr(model.fruit) if model.kind == "weberpenn" else "",
        "seed": int(seed),
    }
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:24], desc


def build_helios_tree(
    species: str,
    seed: int,
    age_days: float | None = None,
    trunk_height_m: float | None = None,
    use_cache: bool = True,
) -> tuple[TreeWithFruit, float]:
    """One Helios tree in its own frame, from the cache when it was grown before; also returns Helios'
    mean leaf solid fraction."""
    if species not in HELIOS_MODELS:
        raise ValueError(f"unknown Helios species {species!r}; expected one of {', '.join(HELIOS_MODELS)}")
    model = HELIOS_MODELS[species]
    params = dict(model.build_parameters)
    if trunk_height_m is not None:
        if not model.trunk_param:
            raise ValueError(f"trunk_height_m: the Helios {species} model has no trunk height parameter")
        params["trunk_height"] = float(trunk_height_m)
    if age_days is not None and not age_days > 0:
        raise ValueError(f"age_days must be > 0, got {age_days}")
    key, desc = tree_cache_key(species, seed, age_days, params)
    path = cache_dir() / f"{key}.npz"
    data = None
    if use_cache and path.exists():
        try:
            with np.load(path) as f:
                data = {k: f[k] for k in f.files}
        except (OSError, ValueError):
            data = None  # a torn cache file is grown again
    if data is None:
        with _quiet_stdout():
            if model.kind == "weberpenn":
                data = _grow_weberpenn(model, seed)
            else:
                age = float(age_days if age_days is not None else model.age_days)
                data = _grow_plantarchitecture(model, seed, age, params)
        if use_cache:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez_compressed(tmp, **data, desc=np.array(json.dumps(desc)))
            os.replace(tmp, path)
    if model.kind == "plantarchitecture" and len(data["fruit_radius"]) == 0:
        log.warning(
            "Helios %s at %s d (seed %d) carries no fruit: a dormant age? try another --helios-age",
            species,
            age_days if age_days is not None else model.age_days,
            seed,
        )
    tree = TreeWithFruit(
        vertices=np.asarray(data["vertices"], float),
        faces=np.asarray(data["faces"], np.int64),
        face_part=np.asarray(data["face_part"], np.int8),
        face_fruit_local=np.asarray(data["face_fruit_local"], np.int32),
        fruit_center=np.asarray(data["fruit_center"], float).reshape(-1, 3),
        fruit_radius=np.asarray(data["fruit_radius"], float),
    )
    return tree, float(data["leaf_solid_fraction"])


def _scale_fruit(tree: TreeWithFruit, radius_m: float) -> None:
    """Scale each fruit mesh about its centre to the requested radius (in place)."""
    fruit_faces = tree.face_fruit_local >= 0
    for k in range(len(tree.fruit_radius)):
        vid = np.unique(tree.faces[fruit_faces & (tree.face_fruit_local == k)])
        c = tree.fruit_center[k]
        tree.vertices[vid] = c + (tree.vertices[vid] - c) * (radius_m / max(tree.fruit_radius[k], 1e-9))
        tree.fruit_radius[k] = radius_m


def build_helios_orchard(
    layout: OrchardLayout,
    seed: int = 0,
    *,
    trunk_height_m: float | None = None,
    fruit_radius_m: float | None = None,
    age_days: float | None = None,
    ground_margin_m: float = 6.0,
    use_cache: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> Orchard:
    """Like `sim.orchard_gen.build_orchard`, with trees grown by Helios (same layout and ids)."""
    if fruit_radius_m is not None and not fruit_radius_m > 0:
        raise ValueError(f"build_helios_orchard: fruit_radius_m must be > 0, got {fruit_radius_m}")
    names = [str(n).strip().lower() for n in layout.species_names]
    bad = [n for n in names if n not in HELIOS_MODELS]
    if bad:
        raise ValueError(
            f"build_helios_orchard: unknown species {bad or names}; expected one of "
            f"{', '.join(HELIOS_MODELS)}"
        )
    solid: list[float] = []

    def grow(tid: int, rng: np.random.Generator) -> tuple[TreeWithFruit, str]:
        sp = names[tid % len(names)]
        tree_seed = int(derive_rng(seed, f"helios/tree/{tid}").integers(0, 2**31 - 1))
        th = trunk_height_m if HELIOS_MODELS[sp].trunk_param else None
        t, sf = build_helios_tree(sp, tree_seed, age_days, th, use_cache)
        solid.append(sf)
        if fruit_radius_m is not None:
            _scale_fruit(t, fruit_radius_m)
        return t, sp

    orchard = lay_out(grow, "helios", layout, seed, ground_margin_m, progress=progress)
    orchard.meta.update(  # the leaf fraction is known once every tree has grown
        species=names,
        helios_models=[HELIOS_MODELS[n].label for n in names],
        age_days=[age_days if age_days is not None else HELIOS_MODELS[n].age_days for n in names],
        leaf_solid_fraction=float(np.mean(solid)),
    )
    return orchard
