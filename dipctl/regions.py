"""Point location in a polyhedral partition stored as stacked inequalities.

A partition with ``n_regions`` regions stores every region's inequalities in one matrix:
region ``i`` is ``{θ : A[o[i]:o[i+1]] θ ≤ b[o[i]:o[i+1]]}`` with ``o = offsets``. The rows are
scaled so that ``b - A θ`` is the Euclidean distance to the facet *measured in the parameter box
scaled to [-1, 1]* (see :mod:`dipctl.mpqp`), so one tolerance means the same thing in every
direction and in every region: θ is inside region ``i`` when ``min(b - A θ) ≥ -tol`` over the
region's rows.

Two locators, with the same answer (see :func:`choose_region`: the lowest region index that
contains θ; in the band of width tol around the partition, the nearest region; -1 if none):

- :func:`locate_all` evaluates every row for a block of points at once (numpy, no Python loop over
  points). Its cost grows with the total number of rows.
- :class:`SearchTree` first narrows the candidates with a k-d tree over the regions' bounding
  boxes, then checks only the candidates' rows. Use it for large partitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Rows x points evaluated at once in :func:`locate_all` (bounds the temporary memory).
_BLOCK_ENTRIES = 2_000_000


def locate_all(A, b, offsets, theta, tol):
    """Lowest index of the region containing each point, by checking every region.

    Parameters
    ----------
    A : ndarray, shape (total_rows, ntheta)
    b : ndarray, shape (total_rows,)
    offsets : ndarray of int, shape (n_regions + 1,)
        Region ``i`` owns rows ``offsets[i]:offsets[i+1]``; every region has at least one row.
    theta : ndarray, shape (n, ntheta)
    tol : float
        A point is inside a region when every scaled slack ``b - A θ`` is at least ``-tol``.

    Returns
    -------
    ndarray of int, shape (n,)
        Region index, or -1 where no region contains the point.
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    n_regions = len(offsets) - 1
    out = np.full(n, -1, dtype=np.int64)
    if n_regions == 0 or n == 0:
        return out
    starts = np.asarray(offsets[:-1], dtype=np.int64)
    block = max(1, _BLOCK_ENTRIES // max(1, A.shape[0]))
    for s in range(0, n, block):
        th = theta[s : s + block]
        slack = b[:, None] - A @ th.T  # (total_rows, block)
        worst = np.minimum.reduceat(slack, starts, axis=0)  # (n_regions, block)
        out[s : s + block] = choose_region(worst, tol)
    return out


#: Slacks above -_TIE count as "inside" exactly (rounding of b - Aθ on a facet is ~1e-16).
_TIE = 1e-12


def choose_region(worst, tol):
    """Pick a region for each point from the smallest slack of each candidate region.

    Parameters
    ----------
    worst : ndarray, shape (n_candidates, n)
        ``min(b_i - A_i θ)`` of candidate region i (in ascending index order) at each point.
    tol : float

    Returns
    -------
    ndarray of int, shape (n,)
        Position in the candidate list: the lowest candidate that contains the point (slack
        >= -1e-12, so on a shared facet the lowest index); if none does, the candidate that is
        nearest (largest smallest slack) provided it is within ``tol``; else -1. Preferring a
        region the point is really in matters: the band of width tol beyond a facet belongs to
        the neighbour, whose law is exact there, while extrapolating the lower-index region's
        law into it is off by tol times the jump in the laws' gradients (4e-4 on the study's
        problem).
    """
    inside = worst >= -_TIE
    first = np.argmax(inside, axis=0)
    nearest = np.argmax(worst, axis=0)
    near_ok = worst[nearest, np.arange(worst.shape[1])] >= -tol
    return np.where(inside.any(axis=0), first, np.where(near_ok, nearest, -1))


@dataclass(frozen=True)
class SearchTree:
    """A k-d tree over region bounding boxes, for fast point location in large partitions.

    Leaves hold at most ``leaf_size`` region indices; a point descends to the one leaf whose cell
    contains it (cells split the parameter box along one coordinate at a time), and only the
    regions listed in that leaf are checked. A region is listed in every leaf whose cell its
    bounding box (widened by the tolerance) meets, so the answer equals :func:`locate_all`'s.

    Attributes
    ----------
    split_dim, split_val : ndarray, shape (n_nodes,)
        Internal nodes: go to ``left`` when ``θ[split_dim] <= split_val``, else ``right``.
        Leaves have ``split_dim == -1``.
    left, right : ndarray of int, shape (n_nodes,)
    leaf_start, leaf_stop : ndarray of int, shape (n_nodes,)
        A leaf's region indices are ``items[leaf_start:leaf_stop]`` (sorted ascending).
    items : ndarray of int
    """

    split_dim: np.ndarray
    split_val: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf_start: np.ndarray
    leaf_stop: np.ndarray
    items: np.ndarray

    @staticmethod
    def build(box_lo, box_hi, lower, upper, leaf_size=16, max_depth=40):
        """Build the tree.

        Parameters
        ----------
        box_lo, box_hi : ndarray, shape (n_regions, ntheta)
            Bounding box of every region (already widened by the location tolerance).
        lower, upper : ndarray, shape (ntheta,)
            The parameter box (the root cell).
        leaf_size : int
            Stop splitting when a cell lists at most this many regions.
        """
        split_dim, split_val, left, right, leaf_start, leaf_stop = [], [], [], [], [], []
        items: list[np.ndarray] = []
        n_items = 0

        def new_node():
            for lst in (split_dim, split_val, left, right, leaf_start, leaf_stop):
                lst.append(-1)
            return len(split_dim) - 1

        root = new_node()
        lower, upper = np.array(lower, float), np.array(upper, float)
        stack = [(root, np.arange(box_lo.shape[0]), lower, upper, 0)]
        while stack:
            node, ids, lo, hi, depth = stack.pop()
            best = None
            if len(ids) > leaf_size and depth < max_depth:
                # Split the widest side of the cell at the median of the regions' box centres;
                # keep the split only if it actually separates regions.
                widths = hi - lo
                for dim in np.argsort(-widths)[:3]:
                    centres = 0.5 * (box_lo[ids, dim] + box_hi[ids, dim])
                    val = float(np.median(centres))
                    val = min(max(val, lo[dim]), hi[dim])
                    in_left = box_lo[ids, dim] <= val
                    in_right = box_hi[ids, dim] >= val
                    worst = max(in_left.sum(), in_right.sum())
                    if worst < len(ids) and (best is None or worst < best[0]):
                        best = (worst, dim, val, in_left, in_right)
            if best is None:
                leaf_start[node] = n_items
                items.append(np.sort(ids))
                n_items += len(ids)
                leaf_stop[node] = n_items
                continue
            _, dim, val, in_left, in_right = best
            split_dim[node], split_val[node] = int(dim), val
            lnode, rnode = new_node(), new_node()
            left[node], right[node] = lnode, rnode
            lhi = hi.copy()
            lhi[dim] = val
            rlo = lo.copy()
            rlo[dim] = val
            stack.append((lnode, ids[in_left], lo, lhi, depth + 1))
            stack.append((rnode, ids[in_right], rlo, hi, depth + 1))
        return SearchTree(
            split_dim=np.array(split_dim, dtype=np.int64),
            split_val=np.array(split_val, dtype=float),
            left=np.array(left, dtype=np.int64),
            right=np.array(right, dtype=np.int64),
            leaf_start=np.array(leaf_start, dtype=np.int64),
            leaf_stop=np.array(leaf_stop, dtype=np.int64),
            items=np.concatenate(items) if items else np.zeros(0, dtype=np.int64),
        )

    def leaves(self, theta):
        """Leaf node of every point, vectorised over points. theta: (n, ntheta) -> (n,) int."""
        node = np.zeros(theta.shape[0], dtype=np.int64)
        active = self.split_dim[node] >= 0
        while active.any():
            idx = np.nonzero(active)[0]
            nd = node[idx]
            go_left = theta[idx, self.split_dim[nd]] <= self.split_val[nd]
            node[idx] = np.where(go_left, self.left[nd], self.right[nd])
            active[idx] = self.split_dim[node[idx]] >= 0
        return node

    def locate(self, A, b, offsets, theta, tol):
        """Same contract as :func:`locate_all`, checking only the regions of each point's leaf."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        n = theta.shape[0]
        out = np.full(n, -1, dtype=np.int64)
        if n == 0:
            return out
        leaf = self.leaves(theta)
        offsets = np.asarray(offsets, dtype=np.int64)
        # Group the points by leaf; within a leaf, test candidate regions in ascending order,
        # vectorised over the leaf's points (the lowest index wins).
        order = np.argsort(leaf, kind="stable")
        sorted_leaf = leaf[order]
        bounds = np.flatnonzero(np.diff(sorted_leaf)) + 1
        for group in np.split(order, bounds):
            if len(group) == 0:
                continue
            lf = leaf[group[0]]
            cand = self.items[self.leaf_start[lf] : self.leaf_stop[lf]]
            if len(cand) == 0:
                continue
            rows = np.concatenate([np.arange(offsets[r], offsets[r + 1]) for r in cand])
            counts = offsets[cand + 1] - offsets[cand]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            th = theta[group]
            slack = b[rows, None] - A[rows] @ th.T
            worst = np.minimum.reduceat(slack, starts, axis=0)
            pick = choose_region(worst, tol)
            out[group] = np.where(pick >= 0, cand[pick], -1)
        return out
