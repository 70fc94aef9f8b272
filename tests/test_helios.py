"""The Helios backend: one small (young) Helios tree through the same Orchard checks as ours."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyhelios", reason="the helios extra (pyhelios3d) is not installed")

from test_orchard import check_ids  # noqa: E402  (pytest puts tests/ on sys.path)

from sim.helios import HELIOS_MODELS, build_helios_orchard, build_helios_tree  # noqa: E402
from sim.orchard import ARRAYS, PART_BRANCH, PART_FRUIT, PART_GROUND, PART_LEAF, PART_TRUNK, Orchard  # noqa: E402
from sim.orchard_gen import OrchardLayout  # noqa: E402

YOUNG_DAYS = 550  # a walnut this young builds in about 1.5 s and already carries some fruit


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    import os

    root = tmp_path_factory.mktemp("canopy-cache")
    old = os.environ.get("CANOPY_CACHE")
    os.environ["CANOPY_CACHE"] = str(root)
    yield root
    if old is None:
        del os.environ["CANOPY_CACHE"]
    else:
        os.environ["CANOPY_CACHE"] = old


@pytest.fixture(scope="module")
def small_walnut(cache):
    return build_helios_orchard(OrchardLayout(species="walnut", jitter_m=0.0), 11, age_days=YOUNG_DAYS)


def test_helios_walnut_parts_ids_and_fruit_table(small_walnut):
    o = small_walnut
    parts = np.bincount(o.face_part, minlength=5)
    for p in (PART_GROUND, PART_TRUNK, PART_BRANCH, PART_LEAF, PART_FRUIT):
        assert parts[p] > 0, p
    assert o.n_fruit >= 1
    check_ids(o, sphere_rtol=0.3)  # Helios fruit are near-spheres (walnuts are a little oblong)
    # a young walnut: a couple of metres tall, standing on the origin
    top = o.triangles()[o.face_part != PART_GROUND][..., 2].max()
    assert 1.0 < top < 4.0
    trunk = o.vertices[np.unique(o.faces[o.face_part == PART_TRUNK])]
    assert np.linalg.norm(trunk[trunk[:, 2] < 0.2][:, :2].mean(0)) < 0.1
    # fruit: walnut-sized, hanging above the ground, each fruit mesh around its centre
    assert np.all((o.fruit_radius > 0.01) & (o.fruit_radius < 0.08))
    assert np.all(o.fruit_center[:, 2] > 0.2)
    assert 0.0 < o.meta["leaf_solid_fraction"] <= 1.0


def test_helios_tree_is_cached_and_deterministic(small_walnut, cache):
    files = list((cache / "helios").glob("*.npz"))
    assert len(files) == 1
    again = build_helios_orchard(OrchardLayout(species="walnut", jitter_m=0.0), 11, age_days=YOUNG_DAYS)
    for name in ARRAYS:
        assert np.array_equal(getattr(again, name), getattr(small_walnut, name)), name
    # regrown without the cache, Helios gives the same tree for the same seed
    tree_seed = small_walnut  # the orchard's tree 0
    fresh, _ = build_helios_tree("walnut", _tree_seed(11, 0), YOUNG_DAYS, use_cache=False)
    assert len(fresh.faces) == tree_seed.n_faces - 2  # all but the two ground triangles
    assert np.allclose(fresh.fruit_center, small_walnut.fruit_center)


def _tree_seed(seed, tid):
    from runtime import derive_rng

    return int(derive_rng(seed, f"helios/tree/{tid}").integers(0, 2**31 - 1))


def test_helios_orchard_npz_round_trip(small_walnut, tmp_path):
    back = Orchard.load_npz(small_walnut.save_npz(tmp_path / "h.npz"))
    for name in ARRAYS:
        assert np.array_equal(getattr(back, name), getattr(small_walnut, name))


def test_helios_bad_values():
    with pytest.raises(ValueError, match="unknown species"):
        build_helios_orchard(OrchardLayout(species="pear"))
    with pytest.raises(ValueError, match="tree_spacing_m"):
        OrchardLayout(tree_spacing_m=0)
    with pytest.raises(ValueError, match="trunk height"):
        build_helios_tree("olive", 1, trunk_height_m=1.0)
    assert {"walnut", "almond", "apple", "olive", "orange"} <= set(HELIOS_MODELS)


def test_cli_helios_uses_the_cache(small_walnut, cache, tmp_path):
    from canopy.cli import main

    out = tmp_path / "h"
    args = ["orchard", "--out", str(out), "--helios", "--helios-age", str(YOUNG_DAYS), "--rows", "1"]
    rc = main([*args, "--trees-per-row", "1", "--seed", "11", "--jitter", "0"])
    assert rc == 0
    o = Orchard.load_npz(out / "orchard.npz")
    for name in ARRAYS:
        assert np.array_equal(getattr(o, name), getattr(small_walnut, name)), name
    assert (out / "orchard.ply").stat().st_size > 0 and (out / "fruits.csv").stat().st_size > 0
    assert main(["orchard", "--out", str(out), "--helios-age", "100"]) == 2  # needs --helios
    assert main(["orchard", "--out", str(out), "--helios", "--species", "pear"]) == 2
