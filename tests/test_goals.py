"""Goal sampling and geodesic fields on hand-made navigation grids (closed forms)."""

import numpy as np
import pytest
import torch
from scipy import ndimage

from sidp_data.errors import InputDataError
from sidp_data.goals import (GEODESIC_UNREACHABLE, GeodesicField, GeodesicFields, GoalConfig, geodesic_from,
                             sample_scene_goals)

CELL = 0.05
# Fast marching (scikit-fmm, 2nd order, seeded with an exact circle of 3 cells) is within
# 1 % of the true distance from 1 m on (FORMATS.md: ~0.7 %); below 1 m no goal is sampled.
FMM_REL_TOL = 0.01
# Geodesic >= Euclidean up to the method's error, in metres (max seen 0.9 cm at 0.05 m cells).
FMM_ABS_TOL = 0.02


def room(nx=200, ny=160, wall=None):
    t = np.ones((nx, ny), bool)
    t[[0, -1], :] = False
    t[:, [0, -1]] = False
    if wall is not None:
        t[wall] = False
    isl, _ = ndimage.label(t, np.ones((3, 3)))
    return t, isl.astype(np.int32)


def centres(shape):
    return np.meshgrid(np.arange(shape[0]) * CELL, np.arange(shape[1]) * CELL, indexing="ij")


@pytest.mark.parametrize("p", [(2.0, 2.0), (5.013, 3.037), (8.9, 6.6)])
def test_open_room_geodesic_is_euclidean(p):
    t, _ = room()
    d = geodesic_from(t, CELL, np.zeros(2), p)
    X, Y = centres(t.shape)
    e = np.hypot(X - p[0], Y - p[1])
    m = t & (e >= 1.0)
    assert np.max(np.abs(d[m] - e[m]) / e[m]) < FMM_REL_TOL
    assert np.isinf(d[~t]).all()


def test_geodesic_around_a_wall_matches_the_corner_path():
    # A wall across x = 5 m from y = 0 up to y = 6 m; going from (3, 2) to (7, 2) passes its end.
    t, _ = room(wall=(slice(99, 102), slice(0, 121)))
    d = geodesic_from(t, CELL, np.zeros(2), (3.0, 2.0))
    corner = np.array([5.0, 6.1])  # the wall's free corner, where the shortest path bends
    want = np.linalg.norm(corner - [3, 2]) + np.linalg.norm([7, 2] - corner)
    got = d[140, 40]
    assert got == pytest.approx(want, rel=0.02)
    assert got >= np.hypot(4, 0) - FMM_ABS_TOL


def test_unreachable_is_inf_never_nan():
    t, _ = room(wall=(slice(99, 102), slice(None)))  # two rooms, no door
    d = geodesic_from(t, CELL, np.zeros(2), (2.0, 2.0))
    assert np.isinf(d[150, 80]) and not np.isnan(d).any()
    f = GeodesicField(d, np.zeros(2), CELL, 0)
    out = f.distance(np.array([[2.5, 2.0], [7.5, 4.0], [-3.0, 1.0], [np.nan, 1.0]]))
    assert np.isfinite(out[0]) and np.isinf(out[1:]).all() and not np.isnan(out).any()


def _starts():
    return [dict(start_id=0, base_x_m=2.0, base_y_m=2.0, base_yaw_rad=0.3),
            dict(start_id=1, base_x_m=7.0, base_y_m=5.5, base_yaw_rad=2.0),
            dict(start_id=2, base_x_m=0.0, base_y_m=0.0, base_yaw_rad=0.0)]  # on the border: not traversable


def test_goal_rules():
    t, isl = room(wall=(slice(99, 102), slice(0, 121)))
    cfg = GoalConfig(goals_per_start=20, agnostic_per_start=6, seed=3)
    sg = sample_scene_goals("s", t, isl, np.zeros(2), CELL, _starts(), cfg)
    assert sg.skipped_starts == 1
    starts = {s["start_id"]: s for s in _starts()}
    bins = {name: (lo, hi) for name, lo, hi in cfg.bins_m}
    order = [b[0] for b in sorted(cfg.bins_m, key=lambda b: b[1])]
    for r in sg.rows:
        i, j = int(round(r["goal_x_m"] / CELL)), int(round(r["goal_y_m"] / CELL))
        st = starts[r["start_id"]]
        si, sj = int(round(st["base_x_m"] / CELL)), int(round(st["base_y_m"] / CELL))
        assert t[i, j] and isl[i, j] == isl[si, sj]
        assert r["geodesic_m"] >= r["euclidean_m"] - FMM_ABS_TOL
        assert r["euclidean_m"] == pytest.approx(np.hypot(r["goal_x_m"] - st["base_x_m"], r["goal_y_m"] - st["base_y_m"]))
        # Start-frame goal: rotate the world offset by -yaw.
        c, s = np.cos(st["base_yaw_rad"]), np.sin(st["base_yaw_rad"])
        assert r["goal_x_base_m"] * c - r["goal_y_base_m"] * s + st["base_x_m"] == pytest.approx(r["goal_x_m"])
        if r["kind"] == "agnostic":
            assert r["difficulty"] == "agnostic"
            assert 3.0 <= r["euclidean_m"] <= 5.0
            bearing = np.arctan2(r["goal_y_base_m"], r["goal_x_base_m"])
            assert abs(bearing) <= np.deg2rad(60) + 1e-9
            assert np.isfinite(r["geodesic_m"])
        else:
            assert cfg.min_geodesic_m <= r["geodesic_m"] <= cfg.max_geodesic_m
            # Label = geodesic bin, one level up when the detour ratio is large.
            base = next(k for k in order if bins[k][0] <= r["geodesic_m"] < bins[k][1])
            want = order[min(order.index(base) + 1, len(order) - 1)] if r["ratio"] >= cfg.detour_promote_ratio else base
            assert r["difficulty"] == want
    kinds = [r["kind"] for r in sg.rows]
    assert kinds.count("agnostic") == 12 and kinds.count("point") == 40
    # Fields: the stored distance at the start equals the pair's geodesic, within the FMM error.
    F = GeodesicFields(_FakeArray(sg.fields_cm), {"origin_xy_m": sg.crop_origin_xy_m.tolist(), "cell_m": CELL})
    for r in sg.rows[:10]:
        st = starts[r["start_id"]]
        d = F.field(r["goal_id"]).distance(np.array([[st["base_x_m"], st["base_y_m"]]]))[0]
        assert d == pytest.approx(r["geodesic_m"], abs=0.03 + 0.01 * r["geodesic_m"])


class _FakeArray:
    """A numpy array standing in for the zarr array (same indexing)."""

    def __init__(self, a):
        self.a = a
        self.shape = a.shape

    def __getitem__(self, k):
        return self.a[k]


def test_same_seed_same_goals_and_other_seed_differs():
    t, isl = room()
    a = sample_scene_goals("s", t, isl, np.zeros(2), CELL, _starts()[:2], GoalConfig(seed=1))
    b = sample_scene_goals("s", t, isl, np.zeros(2), CELL, _starts()[:2], GoalConfig(seed=1))
    c = sample_scene_goals("s", t, isl, np.zeros(2), CELL, _starts()[:2], GoalConfig(seed=2))
    assert a.rows == b.rows and np.array_equal(a.fields_cm, b.fields_cm)
    assert a.rows != c.rows


def test_near_straight_pairs_are_down_sampled():
    t, isl = room(wall=(slice(99, 102), slice(0, 121)))
    st = _starts()[0]
    cfg = GoalConfig(goals_per_start=300, mix=(("easy", 0.5), ("medium", 0.5)), agnostic_per_start=0, seed=0,
                     detour_promote_ratio=10.0)
    sg = sample_scene_goals("s", t, isl, np.zeros(2), CELL, [st], cfg)
    chosen = np.array([r["ratio"] for r in sg.rows])
    d = geodesic_from(t, CELL, np.zeros(2), (st["base_x_m"], st["base_y_m"]))
    X, Y = centres(t.shape)
    e = np.hypot(X - st["base_x_m"], Y - st["base_y_m"])
    cand = t & np.isfinite(d) & (d >= 1.0) & (d < 6.0)
    straight_share = np.mean(d[cand] / e[cand] < 1.1)
    # Kept with probability 20 (r - 0.98)^2 <= 0.2: the odds of a straight pair among the
    # chosen goals fall at least 5x below its odds among candidates.
    chosen_share = np.mean(chosen < 1.1)
    assert straight_share > 0.5 and 0 < chosen_share < 1
    odds = lambda q: q / (1 - q)  # noqa: E731
    assert odds(chosen_share) < 0.2 * odds(straight_share)


def test_shortfall_reported_and_strict_refuses():
    t, isl = room(nx=60, ny=60)  # 3 x 3 m: no hard goals (>= 6 m) exist
    starts = [dict(start_id=0, base_x_m=1.5, base_y_m=1.5, base_yaw_rad=0.0)]
    sg = sample_scene_goals("s", t, isl, np.zeros(2), CELL, starts, GoalConfig(agnostic_per_start=0))
    assert sg.shortfall.get("hard") == GoalConfig().quotas()["hard"]
    with pytest.raises(InputDataError, match="hard 0/"):
        sample_scene_goals("s", t, isl, np.zeros(2), CELL, starts, GoalConfig(agnostic_per_start=0, strict_quotas=True))


def test_bad_grids_and_configs():
    t, isl = room()
    with pytest.raises(InputDataError, match="no traversable cell"):
        sample_scene_goals("s", np.zeros_like(t), isl, np.zeros(2), CELL, _starts(), GoalConfig())
    with pytest.raises(InputDataError, match="all 1 starts"):
        sample_scene_goals("s", t, isl, np.zeros(2), CELL, _starts()[2:], GoalConfig())
    with pytest.raises(ValueError, match="sum to 1"):
        GoalConfig(mix=(("easy", 0.5), ("hard", 0.2)))
    with pytest.raises(ValueError, match="not bins"):
        GoalConfig(mix=(("trivial", 1.0),))
    with pytest.raises(ValueError, match="can never be met"):
        GoalConfig(max_geodesic_m=2.0)
    with pytest.raises(ValueError, match="overlap"):
        GoalConfig(bins_m=(("easy", 1, 4), ("medium", 3, 6), ("hard", 6, 99)))


def test_torch_lookup_matches_numpy():
    t, isl = room()
    fields = np.stack([np.round(geodesic_from(t, CELL, np.zeros(2), p) * 100) for p in [(2, 2), (7, 5)]])
    fields = np.where(np.isfinite(fields), fields, GEODESIC_UNREACHABLE).astype(np.uint16)
    F = GeodesicFields(_FakeArray(fields), {"origin_xy_m": [0.0, 0.0], "cell_m": CELL})
    pts = np.random.default_rng(0).uniform(-0.5, 10.5, (2, 500, 2))
    got = F.distance_torch(torch.tensor([0, 1]), torch.from_numpy(pts)).numpy()
    for g in range(2):
        want = F.field(g).distance(pts[g])
        np.testing.assert_allclose(got[g], want, rtol=1e-5)


# -- through the store ------------------------------------------------------------------
def test_store_goals_and_fields(store_maps):
    import sidp_data

    store = sidp_data.open_store(store_maps)
    for sid in store.scenes:
        goals = store.goals(sid).to_pylist()
        nav = store.nav(sid)
        starts = {r["start_id"]: r for r in store.start_table(sid).to_pylist()}
        assert {g["kind"] for g in goals} == {"point", "agnostic"}
        for g in goals:
            ij = nav.to_cell([[g["goal_x_m"], g["goal_y_m"]]])[0]
            st = starts[g["start_id"]]
            sij = nav.to_cell([[st["base_x_m"], st["base_y_m"]]])[0]
            assert nav.traversable[ij[0], ij[1]] and nav.island[ij[0], ij[1]] == nav.island[sij[0], sij[1]]
            f = store.geodesic(sid, g["goal_id"])
            at_goal, at_start = f.distance(np.array([[g["goal_x_m"], g["goal_y_m"]], [st["base_x_m"], st["base_y_m"]]]))
            assert at_goal < 0.1
            # Fast marching from the start and from the goal agree to the method's 1 % plus 1.5
            # cells (max seen 1.4 cells on 0.1 m grids): near obstacle corners the first-order
            # front differs with its direction; a start on an island's edge sits between cells.
            assert at_start == pytest.approx(g["geodesic_m"], abs=1.5 * nav.voxel_size_m + 0.01 * g["geodesic_m"])


def test_same_seed_identical_tables_through_the_store(store_v05, tmp_path):
    import shutil

    import sidp_data
    from sidp_data.goals import sample_goals
    from sidp_data.maps import MapsConfig, build_esdf

    tables = []
    for run in ("a", "b"):
        dst = tmp_path / run
        shutil.copytree(store_v05, dst)
        build_esdf(dst, MapsConfig(voxel_size_m=0.1))
        sample_goals(dst, GoalConfig(goals_per_start=5, agnostic_per_start=2, seed=9))
        s = sidp_data.open_store(dst)
        tables.append([s.goals(sid) for sid in s.scenes])
    assert all(a.equals(b) for a, b in zip(*tables))


def test_scene_without_maps_is_named(store_v05):
    from sidp_data.errors import StoreError
    from sidp_data.goals import sample_goals

    with pytest.raises(StoreError, match="synth_d435i__scene_0000' has no navigation maps"):
        sample_goals(store_v05, GoalConfig())


def test_goals_lookup_speed_is_vectorised(store_maps):
    """Not a timing test: a million points go through one call without a Python loop."""
    import sidp_data

    store = sidp_data.open_store(store_maps)
    sid = store.scenes[0]
    f = store.geodesic(sid, 0)
    pts = np.random.default_rng(0).uniform(0, 8, (1_000_000, 2))
    d = f.distance(pts)
    assert d.shape == (1_000_000,) and not np.isnan(d).any()
