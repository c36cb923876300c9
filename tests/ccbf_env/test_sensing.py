"""ccbf_env.cbf.sensing: the dense pass and the k-d tree give the brute-force answer, bit for bit.

The brute force here is written out independently of the module: every pair's squared
distance, the radius test, and Python's stable sort by (distance, index).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ccbf_env.cbf.sensing import DENSE_MAX_PAIRS, ObjectSensing, nearest_within, sensed_pairs

METHODS = ("dense", "tree", "auto")


def brute_pairs(src, tgt, radius, self_offset=None):
    rows, cols = [], []
    for i in range(len(src)):
        for j in range(len(tgt)):
            dx, dy = src[i, 0] - tgt[j, 0], src[i, 1] - tgt[j, 1]
            if self_offset is not None and j == i + self_offset:
                continue
            if radius is None or dx * dx + dy * dy <= radius * radius:
                rows.append(i)
                cols.append(j)
    return np.array(rows, dtype=np.intp), np.array(cols, dtype=np.intp)


def brute_nearest(src, tgt, radius, k, exclude_self=False):
    slots = min(k, len(tgt))
    order = np.zeros((len(src), slots), dtype=np.intp)
    mask = np.zeros((len(src), slots), dtype=bool)
    for i in range(len(src)):
        found = []
        for j in range(len(tgt)):
            dx, dy = tgt[j, 0] - src[i, 0], tgt[j, 1] - src[i, 1]
            d_sq = dx * dx + dy * dy
            if (exclude_self and i == j) or (radius is not None and not d_sq <= radius * radius):
                continue
            found.append((d_sq, j))
        found.sort()
        for slot, (_, j) in enumerate(found[:slots]):
            order[i, slot], mask[i, slot] = j, True
    return order, mask


def assert_same(got, want):
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def point_sets(rng, n, t, kind):
    """Random points; ``"lattice"`` puts them on integer sites (duplicates, many exact ties
    and distances exactly equal to an integer radius)."""
    if kind == "lattice":
        return (rng.integers(0, 6, (n, 2)).astype(float),
                rng.integers(0, 6, (t, 2)).astype(float))
    return rng.uniform(-8, 8, (n, 2)), rng.uniform(-8, 8, (t, 2))


CASES = [(n, t, kind, radius) for n, t in ((0, 5), (4, 0), (1, 1), (7, 30), (40, 60))
         for kind in ("uniform", "lattice") for radius in (None, 2.0, 3.0, 0.0)]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("n", "t", "kind", "radius"), CASES)
def test_sensed_pairs_match_brute_force(method, n, t, kind, radius):
    rng = np.random.default_rng(n * 100 + t)
    src, tgt = point_sets(rng, n, t, kind)
    for offset in (None, 0, 2, -1):
        assert_same(sensed_pairs(src, tgt, radius, self_offset=offset, method=method),
                    brute_pairs(src, tgt, radius, offset))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("n", "t", "kind", "radius"), CASES)
def test_nearest_within_matches_brute_force(method, n, t, kind, radius):
    rng = np.random.default_rng(n * 100 + t + 1)
    src, tgt = point_sets(rng, n, t, kind)
    for k in (0, 1, 3, 4, 100):
        assert_same(nearest_within(src, tgt, radius, k, method=method),
                    brute_nearest(src, tgt, radius, k))
        assert_same(nearest_within(src, src, radius, k, exclude_self=True, method=method),
                    brute_nearest(src, src, radius, k, exclude_self=True))


def test_boundary_distances_count_as_sensed():
    # Distances exactly equal to the radius (3-4-5 triangles) are in; a hair beyond is out.
    src = np.array([[0.0, 0.0]])
    tgt = np.array([[3.0, 4.0], [5.0, 0.0], [0.0, -5.0], [5.0 + 1e-12, 0.0], [-4.0, 3.0]])
    for method in METHODS:
        rows, cols = sensed_pairs(src, tgt, 5.0, method=method)
        np.testing.assert_array_equal(cols, [0, 1, 2, 4])
        order, mask = nearest_within(src, tgt, 5.0, 5, method=method)
        np.testing.assert_array_equal(order[0], [0, 1, 2, 4, 0])  # four ties, then padding
        np.testing.assert_array_equal(mask[0], [True, True, True, True, False])


def test_ties_at_the_cut_go_to_the_lower_index():
    # A ring of 12 equidistant targets around one source: the k kept are the k lowest indices,
    # whatever order the tree meets them in.
    angles = np.arange(12) * np.pi / 6
    tgt = np.column_stack([np.cos(angles), np.sin(angles)]) * 2.0
    tgt = np.round(tgt * 4) / 4  # exactly representable points, several exact ties
    src = np.zeros((1, 2))
    for k in (1, 3, 5):
        want = brute_nearest(src, tgt, 3.0, k)
        for method in METHODS:
            assert_same(nearest_within(src, tgt, 3.0, k, method=method), want)


def test_auto_switches_to_the_tree_above_the_dense_limit():
    rng = np.random.default_rng(7)
    n = int(np.sqrt(DENSE_MAX_PAIRS)) + 20  # n * n above the limit
    pts = rng.uniform(0, 60, (n, 2))
    assert_same(sensed_pairs(pts, pts, 6.0, self_offset=0),
                sensed_pairs(pts, pts, 6.0, self_offset=0, method="dense"))
    assert_same(nearest_within(pts, pts, 6.0, 4, exclude_self=True),
                nearest_within(pts, pts, 6.0, 4, exclude_self=True, method="dense"))


coordinate = st.one_of(st.integers(-6, 6).map(float),
                       st.floats(-6, 6, allow_nan=False, allow_infinity=False))
points = st.integers(0, 25).flatmap(
    lambda n: st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n))


@settings(max_examples=150, deadline=None)
@given(src=points, tgt=points, radius=st.one_of(st.none(), st.sampled_from([0.0, 1.0, 2.5, 5.0]),
                                                 st.floats(0.01, 10)),
       k=st.integers(0, 6))
def test_tree_equals_dense_on_any_points(src, tgt, radius, k):
    src = np.array(src, dtype=float).reshape(-1, 2)
    tgt = np.array(tgt, dtype=float).reshape(-1, 2)
    both = np.concatenate([tgt, src])
    assert_same(sensed_pairs(src, both, radius, self_offset=len(tgt), method="tree"),
                sensed_pairs(src, both, radius, self_offset=len(tgt), method="dense"))
    assert_same(nearest_within(src, tgt, radius, k, method="tree"),
                nearest_within(src, tgt, radius, k, method="dense"))
    assert_same(nearest_within(src, src, radius, k, exclude_self=True, method="tree"),
                brute_nearest(src, src, radius, k, exclude_self=True))


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="shape"):
        sensed_pairs(np.zeros((3, 3)), np.zeros((2, 2)), 1.0)
    with pytest.raises(ValueError, match="method"):
        nearest_within(np.zeros((3, 2)), np.zeros((2, 2)), 1.0, 2, method="kd")
    with pytest.raises(ValueError, match="k must"):
        nearest_within(np.zeros((3, 2)), np.zeros((2, 2)), 1.0, -1)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("robots", [True, False])
@pytest.mark.parametrize("kind", ["uniform", "lattice"])
def test_object_sensing_is_sensed_pairs_over_obstacles_then_robots(method, robots, kind):
    rng = np.random.default_rng(3)
    for n, m in ((0, 4), (5, 0), (1, 1), (30, 40), (80, 200)):
        robots_xy, obstacles = point_sets(rng, n, m, kind)
        sensing = ObjectSensing(obstacles, 2.0, robots=robots)
        for _ in range(2):  # the second call reuses the obstacles' tree
            targets = np.concatenate([obstacles, robots_xy]) if robots else obstacles
            assert_same(sensing.pairs(robots_xy, method=method),
                        brute_pairs(robots_xy, targets, 2.0, m))
            robots_xy = robots_xy + (rng.integers(-1, 2, robots_xy.shape) if kind == "lattice"
                                     else rng.normal(0, 0.5, robots_xy.shape))
