"""Pair searches of the potential fields and the safety layer: every pair for few points, a grid for many.

Both searches return their pairs in one order whatever the path, lexicographic (first index, then
second), so a field summed over them is the same bit for bit either way. Up to 16 USVs that is also
the order in which the numpy controller's KD-tree (scipy's cKDTree, one leaf up to 16 points)
listed them, which keeps today's results; beyond, the fields may differ from it in the last bits.

The grid: square cells of at least the search radius over the points searched, filled by a
counting sort, each point looking only at its own cell and the eight around it (linear in n for a
swarm of bounded density). A distance is "within" when
dx^2 + dy^2 <= radius^2, on either path.

Pairs whose radius is each point's own reach summed (`usv_pairs_within_reach`, the safety layer's
cutoff S8) take another grid: cells of the typical reach, each pair found by the point of the two
with the longer reach, which looks at the cells its own reach's circle touches. A few fast USVs
then search far, the rest near (one widest radius for all: every pair of a gathered 1000-USV
swarm within 190 m examined, 3 ms a step).
"""

from __future__ import annotations

import enum

import numpy as np

from ._jit import jit

__all__ = ["ALL_USV_PAIRS_UP_TO", "DENSE_OBSTACLE_PAIRS_UP_TO", "NeighbourSearch", "obstacle_pairs_within",
           "least_separation_m", "usv_pairs_within", "usv_pairs_within_reach"]

# Where the grid starts to pay, by `python bench/bench_controller.py --pairs` (2026-12-15): USV pairs
# within 20 m, 64 USVs 11.0 us dense / 11.9 grid, 100 USVs 14.5 / 13.3; USV-obstacle pairs within
# 50 m, 100 x 200 27.5 / 94.2 (the grid's cells hold many obstacles), 1000 x 64 66.3 / 44.2.
#: Up to this many USVs every pair is tested.
ALL_USV_PAIRS_UP_TO = 64
#: Up to this many USV-obstacle pairs every one is tested.
DENSE_OBSTACLE_PAIRS_UP_TO = 25000


class NeighbourSearch(enum.Enum):
    """How pairs within a radius are found; AUTO picks by size."""

    AUTO = enum.auto()
    DENSE = enum.auto()
    GRID = enum.auto()


@jit
def _cell_table(points, radius_m):
    """Points binned in square cells of at least radius_m over their bounding box: (x0, y0, cell size,
    columns, rows, start, order), the points of cell (cx, cy) being order[start[c]:start[c + 1]],
    c = cx * rows + cy. Cells grow beyond the radius where there would be more than 16 per point."""
    n = points.shape[0]
    x0, y0 = points[:, 0].min(), points[:, 1].min()
    span = max(points[:, 0].max() - x0, points[:, 1].max() - y0)
    cell_m = max(radius_m, span / np.sqrt(16.0 * n))
    columns = int(np.floor((points[:, 0].max() - x0) / cell_m)) + 1
    rows = int(np.floor((points[:, 1].max() - y0) / cell_m)) + 1
    cell = (np.floor((points[:, 0] - x0) / cell_m).astype(np.int64) * rows
            + np.floor((points[:, 1] - y0) / cell_m).astype(np.int64))
    start = np.zeros(columns * rows + 1, dtype=np.int64)
    for k in range(n):
        start[cell[k] + 1] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for k in range(n):
        order[fill[cell[k]]] = k
        fill[cell[k]] += 1
    return x0, y0, cell_m, columns, rows, start, order


@jit
def _sort_tail(pairs, first, count):
    """Insertion sort of pairs[first:count] by second index: the few neighbours of one point."""
    for k in range(first + 1, count):
        b = pairs[k, 1]
        m = k
        while m > first and pairs[m - 1, 1] > b:
            pairs[m, 1] = pairs[m - 1, 1]
            m -= 1
        pairs[m, 1] = b


@jit
def _scan_cells(p, q, radius_q, self_pairs, table, pairs):
    """Fill `pairs` with the pairs of `_cross_pairs_grid`; their count, or -1 if `pairs` is too short."""
    x0, y0, cell_m, columns, rows, start, order = table
    count = 0
    for a in range(p.shape[0]):
        first = count
        cx = int(np.floor((p[a, 0] - x0) / cell_m))
        cy = int(np.floor((p[a, 1] - y0) / cell_m))
        low, high = max(cy - 1, 0), min(cy + 1, rows - 1)
        if low > high:
            continue
        for column in range(max(cx - 1, 0), min(cx + 1, columns - 1) + 1):
            for s in range(start[column * rows + low], start[column * rows + high + 1]):
                b = order[s]
                if self_pairs and b <= a:
                    continue
                ddx, ddy = p[a, 0] - q[b, 0], p[a, 1] - q[b, 1]
                if ddx * ddx + ddy * ddy <= radius_q[b] * radius_q[b]:
                    if count == pairs.shape[0]:
                        return -1
                    pairs[count, 0], pairs[count, 1] = a, b
                    count += 1
        _sort_tail(pairs, first, count)
    return count


@jit
def _cross_pairs_grid(p, q, radius_q, self_pairs):
    """(a, b) with |p_a - q_b| <= radius_q[b], from a grid over q; with self_pairs (q is p) only a < b."""
    table = _cell_table(q, radius_q.max())
    pairs = np.empty((4 * p.shape[0] + 16, 2), dtype=np.intp)
    count = _scan_cells(p, q, radius_q, self_pairs, table, pairs)
    while count < 0:
        pairs = np.empty((4 * pairs.shape[0], 2), dtype=np.intp)
        count = _scan_cells(p, q, radius_q, self_pairs, table, pairs)
    return pairs[:count].copy()


@jit
def _cell_index(position_in_cells, cells):
    """The cell of a coordinate in cell units, clamped to the grid in floats first: an infinite reach
    (a runaway state) then scans the whole grid instead of converting inf to an integer."""
    return int(min(max(np.floor(position_in_cells), 0.0), cells - 1.0))


@jit
def _scan_reach(p, offset_m, reach_m, factor, table, first, second):
    """Fill first/second with the pairs of `usv_pairs_within_reach`, unordered; their count, or -1 if too short."""
    x0, y0, cell_m, columns, rows, start, order = table
    count = 0
    for a in range(p.shape[0]):
        # a finds (a, b) when b's reach is shorter, or as long and b later: then the pair's radius is
        # at most factor (offset + 2 reach_a), which a's scan covers (1e-9 over it for the rounding).
        scan = factor * (offset_m + 2.0 * reach_m[a]) * (1.0 + 1e-9)
        if not scan <= np.inf:  # NaN: scan everything rather than convert NaN to an index
            scan = np.inf
        xa, ya = p[a, 0], p[a, 1]
        for column in range(_cell_index((xa - scan - x0) / cell_m, columns),
                            _cell_index((xa + scan - x0) / cell_m, columns) + 1):
            # Only the rows of this column that the scan's circle reaches.
            gap = max(0.0, x0 + column * cell_m - xa, xa - x0 - (column + 1) * cell_m)
            if gap > scan:
                continue
            half = np.sqrt(scan * scan - gap * gap)
            low = _cell_index((ya - half - y0) / cell_m, rows)
            high = _cell_index((ya + half - y0) / cell_m, rows)
            for s in range(start[column * rows + low], start[column * rows + high + 1]):
                b = order[s]
                if reach_m[b] > reach_m[a] or (reach_m[b] == reach_m[a] and b <= a):
                    continue
                i, j = min(a, b), max(a, b)
                ddx, ddy = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]
                radius = factor * (offset_m + reach_m[i] + reach_m[j])
                if ddx * ddx + ddy * ddy <= radius * radius:
                    if count == first.shape[0]:
                        return -1
                    first[count], second[count] = i, j
                    count += 1
    return count


@jit
def usv_pairs_within_reach(p: np.ndarray, offset_m: float, reach_m: np.ndarray, factor: float) -> np.ndarray:
    """USV pairs (i < j) with |p_i - p_j| <= factor (offset_m + reach_m[i] + reach_m[j]), shape (k, 2),
    lexicographic: the pairs `usv_pairs_within` at the widest such radius gives, then kept by their own."""
    n = p.shape[0]
    if n < 2:
        return np.empty((0, 2), dtype=np.intp)
    span = max(p[:, 0].max() - p[:, 0].min(), p[:, 1].max() - p[:, 1].min())
    # Cells of a third of the median pair's radius (its scan then looks at about 5 r^2 of cells for a
    # circle of 3.1 r^2), but no more cells than 16 per point.
    cell_m = max(factor * (offset_m + 2.0 * np.median(reach_m)) / 3.0, span / np.sqrt(16.0 * n), 1e-9)
    table = _cell_table(p, cell_m)
    first, second = np.empty(8 * n + 16, dtype=np.intp), np.empty(8 * n + 16, dtype=np.intp)
    count = _scan_reach(p, offset_m, reach_m, factor, table, first, second)
    while count < 0:
        first, second = np.empty(4 * first.shape[0], dtype=np.intp), np.empty(4 * first.shape[0], dtype=np.intp)
        count = _scan_reach(p, offset_m, reach_m, factor, table, first, second)
    # Counting sort by the first index, then each point's few partners by the second.
    start = np.zeros(n + 1, dtype=np.int64)
    for k in range(count):
        start[first[k] + 1] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    pairs = np.empty((count, 2), dtype=np.intp)
    for k in range(count):
        pairs[fill[first[k]], 0] = first[k]
        pairs[fill[first[k]], 1] = second[k]
        fill[first[k]] += 1
    for a in range(n):
        _sort_tail(pairs, start[a], start[a + 1])
    return pairs


@jit
def _usv_pairs_dense(p, radius_m):
    n = p.shape[0]
    r2 = radius_m * radius_m
    pairs = np.empty((n * (n - 1) // 2, 2), dtype=np.intp)
    count = 0
    for a in range(n):
        for b in range(a + 1, n):
            ddx, ddy = p[a, 0] - p[b, 0], p[a, 1] - p[b, 1]
            if ddx * ddx + ddy * ddy <= r2:
                pairs[count, 0], pairs[count, 1] = a, b
                count += 1
    return pairs[:count].copy()


@jit
def usv_pairs_within(p: np.ndarray, radius_m: float, search: NeighbourSearch = NeighbourSearch.AUTO) -> np.ndarray:
    """Unordered USV pairs (i < j) at distance <= radius_m, shape (k, 2), lexicographic."""
    if search == NeighbourSearch.DENSE or (search == NeighbourSearch.AUTO and p.shape[0] <= ALL_USV_PAIRS_UP_TO):
        return _usv_pairs_dense(p, radius_m)
    return _cross_pairs_grid(p, p, np.full(p.shape[0], radius_m), True)


@jit
def _obstacle_pairs_dense(p, obstacles, radius_m):
    m = obstacles.shape[0]
    pairs = np.empty((p.shape[0] * m, 2), dtype=np.intp)
    count = 0
    for a in range(p.shape[0]):
        for b in range(m):
            ddx, ddy = p[a, 0] - obstacles[b, 0], p[a, 1] - obstacles[b, 1]
            if ddx * ddx + ddy * ddy <= radius_m[b] * radius_m[b]:
                pairs[count, 0], pairs[count, 1] = a, b
                count += 1
    return pairs[:count, 0].copy(), pairs[:count, 1].copy()


@jit
def obstacle_pairs_within(
    p: np.ndarray,
    obstacles: np.ndarray,
    radius_m: np.ndarray,
    search: NeighbourSearch = NeighbourSearch.AUTO,
) -> tuple[np.ndarray, np.ndarray]:
    """(USV index, obstacle index) of pairs with |p_i - o_j| <= radius_m[j], by USV then obstacle."""
    dense = search == NeighbourSearch.DENSE or (
        search == NeighbourSearch.AUTO and p.shape[0] * obstacles.shape[0] <= DENSE_OBSTACLE_PAIRS_UP_TO)
    if dense or obstacles.shape[0] == 0:
        return _obstacle_pairs_dense(p, obstacles, radius_m)
    pairs = _cross_pairs_grid(p, obstacles, radius_m, False)
    return pairs[:, 0].copy(), pairs[:, 1].copy()


@jit
def least_separation_m(positions: np.ndarray, guess_m: float) -> np.ndarray:
    """The least distance between two of the n >= 2 points at each step [m], positions (B, n, 2).

    sqrt(dx^2 + dy^2) of the closest pair, from the grid's pairs within a radius that starts at
    `guess_m` and then at the step before's result (swarms move little in a step), doubled until it
    holds a pair: linear in n where a KD-tree per step costs n log n in Python's hands (1 ms at 1000).
    A step with a non-finite position gives NaN.
    """
    out = np.empty(positions.shape[0])
    radius_m = guess_m
    for k in range(positions.shape[0]):
        p = np.ascontiguousarray(positions[k])
        if not np.all(np.isfinite(p)):  # NaN, as every pair at once gives it (and the grid needs finite cells)
            out[k] = np.nan
            continue
        pairs = usv_pairs_within(p, radius_m)
        while pairs.shape[0] == 0:
            radius_m *= 2.0
            pairs = usv_pairs_within(p, radius_m)
        least = np.inf
        for c in range(pairs.shape[0]):
            dx, dy = p[pairs[c, 0], 0] - p[pairs[c, 1], 0], p[pairs[c, 0], 1] - p[pairs[c, 1], 1]
            least = min(least, dx * dx + dy * dy)
        out[k] = np.sqrt(least)
        radius_m = out[k] * 1.25 + 1e-9
    return out
