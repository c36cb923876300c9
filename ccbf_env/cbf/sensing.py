"""Who senses whom: pairs within a sensing radius, and the k nearest of them.

Both questions have one exact answer, the one a dense pass over every (source, target) pair
gives: a target is sensed when its squared centre distance ``dx * dx + dy * dy`` (computed
elementwise in float64) is at most ``radius * radius``. A dense pass costs O(n t); above
:data:`DENSE_MAX_PAIRS` candidate pairs a k-d tree (scipy's ``cKDTree``) finds a superset of
the answer in O((n + t) log t + pairs), with the radius widened by a relative
:data:`REACH_SLACK`, and the exact test above then decides every candidate. The two paths
therefore return the same arrays, bit for bit (``method`` picks one, for the tests).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]
Method = Literal["auto", "dense", "tree"]

DENSE_MAX_PAIRS = 12_000
"""Source x target sizes up to which the dense pass runs: measured faster there (2 shared x86
cores, random fields: dense ahead at 10,800 pairs, the tree twice as fast at 19,200)."""
REACH_SLACK = 1e-8
"""Relative widening of the radius for the tree's candidates (their float rounding is far
smaller), and the relative margin by which a k-nearest answer must clear the tree's bound."""


def _points(values: ArrayLike, name: str) -> FloatArray:
    points = np.asarray(values, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name} must be an (n, 2) array of positions, got shape "
                         f"{points.shape}")
    return points


def _use_tree(method: Method, n: int, t: int) -> bool:
    if method not in ("auto", "dense", "tree"):
        raise ValueError(f"method must be 'auto', 'dense' or 'tree', got {method!r}")
    return method == "tree" or (method == "auto" and n * t > DENSE_MAX_PAIRS)


def _reach(radius: float) -> float:
    """The tree's search radius: a little beyond ``radius``, so no sensed pair is missed."""
    return radius * (1.0 + REACH_SLACK) + 1e-100  # squared, still above 0


def sensed_pairs(sources: ArrayLike, targets: ArrayLike, radius: float | None, *,
                 self_offset: int | None = None,
                 method: Method = "auto") -> tuple[IndexArray, IndexArray]:
    """Every (source, target) pair within ``radius``, sorted by source, then target.

    Parameters
    ----------
    sources : (n, 2) positions [m]; targets : (t, 2) positions [m].
    radius : sensing radius [m]; a pair is sensed when (s_x - t_x)^2 + (s_y - t_y)^2 <=
        radius * radius. None: every pair is sensed.
    self_offset : drop the pairs (i, i + self_offset), a source's pair with itself when the
        targets hold the sources from column ``self_offset`` on (0: targets are the sources).
    method : ``"dense"``, ``"tree"`` or ``"auto"`` (dense up to :data:`DENSE_MAX_PAIRS`).

    Returns
    -------
    (rows, cols) : intp index arrays, exactly ``np.nonzero(sensed)`` of the dense (n, t) mask.
    """
    src, tgt = _points(sources, "sources"), _points(targets, "targets")
    n, t = src.shape[0], tgt.shape[0]
    use_tree = _use_tree(method, n, t)
    if n == 0 or t == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty.copy()
    if radius is None:
        rows, cols = np.divmod(np.arange(n * t, dtype=np.intp), t)
        if self_offset is not None:
            keep = cols != rows + self_offset
            rows, cols = rows[keep], cols[keep]
        return rows, cols
    r_sq = float(radius) * float(radius)
    if not use_tree:
        dx = src[:, 0:1] - tgt[None, :, 0]
        dy = src[:, 1:2] - tgt[None, :, 1]
        sensed = dx * dx + dy * dy <= r_sq
        if self_offset is not None:
            own = np.arange(n)
            own = own[(own + self_offset >= 0) & (own + self_offset < t)]
            sensed[own, own + self_offset] = False
        rows, cols = np.nonzero(sensed)
        return rows.astype(np.intp, copy=False), cols.astype(np.intp, copy=False)
    found = cKDTree(src).sparse_distance_matrix(cKDTree(tgt), _reach(float(radius)),
                                                output_type="ndarray")
    rows = found["i"].astype(np.intp)
    cols = found["j"].astype(np.intp)
    dx = src[rows, 0] - tgt[cols, 0]
    dy = src[rows, 1] - tgt[cols, 1]
    keep = dx * dx + dy * dy <= r_sq
    if self_offset is not None:
        keep &= cols != rows + self_offset
    rows, cols = np.divmod(np.sort(rows[keep] * t + cols[keep]), t)
    return rows, cols


def nearest_within(sources: ArrayLike, targets: ArrayLike, radius: float | None, k: int,
                   exclude_self: bool = False, *,
                   method: Method = "auto") -> tuple[IndexArray, NDArray[np.bool_]]:
    """The k nearest sensed targets of every source, nearest first.

    Parameters
    ----------
    sources : (n, 2) positions [m]; targets : (t, 2) positions [m].
    radius : sensing radius [m] (the test of :func:`sensed_pairs`); None: all targets.
    k : slots per source (>= 0).
    exclude_self : targets are the sources; a source never senses itself.
    method : ``"dense"``, ``"tree"`` or ``"auto"`` (dense up to :data:`DENSE_MAX_PAIRS`).

    Returns
    -------
    order : (n, k') target indices, k' = min(k, t): the sensed targets by squared distance,
        ties by index (a stable argsort's order), then padding slots holding 0.
    mask : (n, k') True on the slots that hold a sensed target.
    """
    src, tgt = _points(sources, "sources"), _points(targets, "targets")
    n, t = src.shape[0], tgt.shape[0]
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    use_tree = _use_tree(method, n, t)
    slots = min(k, t)
    r_sq = None if radius is None else float(radius) * float(radius)
    own = np.arange(n) if exclude_self else None
    if slots == 0 or n == 0:
        return np.zeros((n, slots), dtype=np.intp), np.zeros((n, slots), dtype=bool)
    if not use_tree:
        return _dense_nearest(src, tgt, r_sq, slots, own)
    wanted = min(slots + 1 + int(exclude_self), t)  # one more than needed, to prove the cut
    reach = np.inf if radius is None else _reach(float(radius))
    tree_dist, idx = cKDTree(tgt).query(src, k=wanted, distance_upper_bound=reach)
    tree_dist, idx = tree_dist.reshape(n, wanted), idx.reshape(n, wanted)
    valid = idx < t
    idx = np.where(valid, idx, 0)
    sensed, d_sq = _sensed(src[:, None, :], tgt[idx], r_sq)
    sensed &= valid
    if own is not None:
        sensed &= idx != own[:, None]
    keys = np.where(sensed, d_sq, np.inf)
    by_distance = np.lexsort((idx, keys), axis=1)[:, :slots]
    order = np.take_along_axis(idx, by_distance, axis=1)
    mask = np.take_along_axis(sensed, by_distance, axis=1)
    last = np.take_along_axis(keys, by_distance[:, -1:], axis=1)[:, 0]
    if wanted < t:
        # Targets the tree did not return lie at least this far (squared), up to rounding.
        unseen = np.where(valid[:, -1], tree_dist[:, -1] ** 2 * (1.0 - REACH_SLACK), np.inf)
        cut = np.where(mask[:, -1], last, np.inf if r_sq is None else r_sq)
        unsure = np.nonzero(~(cut < unseen))[0]  # a tie or near-tie at the cut: decide densely
        if unsure.size:
            order[unsure], mask[unsure] = _dense_nearest(
                src[unsure], tgt, r_sq, slots, None if own is None else own[unsure])
    return np.where(mask, order, 0), mask


def _sensed(src: FloatArray, tgt: FloatArray,
            r_sq: float | None) -> tuple[NDArray[np.bool_], FloatArray]:
    """(sensed, squared distance) of broadcast source and target positions (..., 2)."""
    dx = tgt[..., 0] - src[..., 0]
    dy = tgt[..., 1] - src[..., 1]
    d_sq = dx * dx + dy * dy
    return (np.isfinite(d_sq) if r_sq is None else d_sq <= r_sq), d_sq


def _dense_nearest(src: FloatArray, tgt: FloatArray, r_sq: float | None, slots: int,
                   own: IndexArray | None) -> tuple[IndexArray, NDArray[np.bool_]]:
    """:func:`nearest_within` over every (source, target) pair; ``own``: each source's own
    target column, never sensed."""
    sensed, d_sq = _sensed(src[:, None, :], tgt[None, :, :], r_sq)
    if own is not None:
        sensed[np.arange(src.shape[0]), own] = False
    keys = np.where(sensed, d_sq, np.inf)
    order = np.argsort(keys, axis=1, kind="stable")[:, :slots]
    mask = np.take_along_axis(sensed, order, axis=1)
    return np.where(mask, order, 0).astype(np.intp, copy=False), mask


class ObjectSensing:
    """:func:`sensed_pairs` of robots against fixed obstacles and, optionally, each other.

    The columns are the M obstacles, then the N robots (a robot never senses itself): exactly
    ``sensed_pairs(P, [obstacles; P], radius, self_offset=M)``, or ``sensed_pairs(P, obstacles,
    radius)`` without ``robots``. The obstacles' tree is built once; the robots' pairs come
    from one tree over the robots (each unordered pair found once, then mirrored).
    """

    def __init__(self, obstacles: ArrayLike, radius: float, robots: bool = True) -> None:
        self.obstacles = _points(obstacles, "obstacles")
        self.radius = float(radius)
        self.robots = robots
        self._tree: cKDTree | None = None

    def pairs(self, positions: ArrayLike, method: Method = "auto",
              ) -> tuple[IndexArray, IndexArray]:
        """(rows, cols) of every sensed (robot, object) pair, sorted by robot, then column."""
        pos = _points(positions, "positions")
        n, m = pos.shape[0], self.obstacles.shape[0]
        columns = m + n if self.robots else m
        if not _use_tree(method, n, columns) or n == 0 or columns == 0:
            targets = np.concatenate([self.obstacles, pos]) if self.robots else self.obstacles
            return sensed_pairs(pos, targets, self.radius, self_offset=m, method="dense")
        r_sq, reach = self.radius * self.radius, _reach(self.radius)
        robot_tree = cKDTree(pos)
        keys = []
        if m:
            if self._tree is None:
                self._tree = cKDTree(self.obstacles)
            found = robot_tree.sparse_distance_matrix(self._tree, reach, output_type="ndarray")
            rows, cols = found["i"].astype(np.intp), found["j"].astype(np.intp)
            dx = pos[rows, 0] - self.obstacles[cols, 0]
            dy = pos[rows, 1] - self.obstacles[cols, 1]
            keep = dx * dx + dy * dy <= r_sq
            keys.append(rows[keep] * columns + cols[keep])
        if self.robots:
            pairs = robot_tree.query_pairs(reach, output_type="ndarray").astype(np.intp)
            i, j = pairs[:, 0], pairs[:, 1]
            dx, dy = pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1]
            keep = dx * dx + dy * dy <= r_sq  # the same value for (i, j) and (j, i)
            i, j = i[keep], j[keep]
            keys += [i * columns + (j + m), j * columns + (i + m)]
        rows, cols = np.divmod(np.sort(np.concatenate(keys)), columns)
        return rows, cols
