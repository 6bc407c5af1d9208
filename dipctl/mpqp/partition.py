"""The engine's result, :class:`Partition` (regions, laws, active sets; point location and
the arrays the cache stores), its errors and warnings, and ``ENGINE_VERSION``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dipctl import regions as _regions

#: Version of the engine (part of the cache key the lead computes). 5: a coverage target is
#: met only when confirmed on a fresh sample (a version-4 file's "met" may not hold). 6: a
#: symmetric problem's regions come in exact mirror pairs (:mod:`dipctl.mpqp.symmetry`), so a
#: build's partition differs from version 5's where a thinness verdict was borderline. 7: the
#: redundancy LPs of a region share one warm-started daqp workspace, a row their maximum calls
#: redundant by less than the LP's known shortfall is re-solved by HiGHS, and the bounding box
#: is padded by that shortfall: a region may keep a redundant row that version 6 dropped, or
#: the reverse (its law and its set are the same), and its bounding box is 3e-6 wider. 8: an
#: active set the lexicographic rule rejects has its degenerate pivots walked to
#: (:func:`~dipctl.mpqp.candidate._lex_alternatives`): where a QP answered only rejected
#: bases at a degenerate vertex, version 7 missed the region the rule keeps (one problem had
#: none at all). A partition without such a rejection (every shipped scenario's, the study's,
#: the benchmarks') is the same as version 7's, bit for bit. 9: a coverage target of at most
#: 99.9 % is refined without the step from a seeded region (:data:`~dipctl.mpqp.refine.
#: _STEP_ABOVE`): fewer regions (2,697 against 8,125 on both-constraints-case1); builds
#: without a target, and with a target above 99.9 %, are version 8's, bit for bit.
ENGINE_VERSION = "9"


class BuildLimitError(RuntimeError):
    """The region build exceeded ``max_regions`` or ``time_limit``."""


def _time_check(t0, time_limit, where):
    """A callable raising :class:`BuildLimitError` once ``time.perf_counter() - t0`` exceeds
    ``time_limit`` (s; None: never), for the loops outside the walk (``where`` says which)."""
    import time

    def check():
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            raise BuildLimitError(f"mpQP build stopped at the time limit of {time_limit:g} s "
                                  f"{where}")

    return check


class AccuracyWarning(UserWarning):
    """The partition failed its own check (:func:`~dipctl.mpqp.check.check_partition`) at some
    parameters: its law is not a certified optimum there. The message names the conditioning and
    what to do."""


@dataclass(frozen=True)
class Partition:
    r"""Explicit solution of an mpQP: regions, affine laws, active sets.

    Region ``i`` is ``{θ : A[o[i]:o[i+1]] θ ≤ b[o[i]:o[i+1]]}`` with ``o = offsets``, in original
    θ units; its non-redundant rows only, the parameter box's faces included where they are
    facets (so the rows alone describe the region ∩ box). Every row is scaled so that
    ``b - A θ`` is the distance to the facet in the scaled box (θ̃ in [-1, 1]). In region i,
    ``z*(θ) = law_F[i] @ θ + law_g[i]``.

    Attributes
    ----------
    n_regions, nz, ntheta : int
    lower, upper : ndarray, shape (ntheta,)
        The parameter box.
    tol : float
        The thinness tolerance (scaled box units): kept regions have Chebyshev radius ≥ tol.
        It decides which regions are kept, never which points are accepted: a point is inside
        a region when every scaled slack is ≥ -:data:`dipctl.regions.LOCATE_EPS` (1e-9).
    A : ndarray, shape (total_rows, ntheta)
    b : ndarray, shape (total_rows,)
    offsets : ndarray of int64, shape (n_regions + 1,)
    law_F : ndarray, shape (n_regions, nz, ntheta)
    law_g : ndarray, shape (n_regions, nz)
    active : ndarray of bool, shape (n_regions, m)
        Active set of each region over the original rows of G (a dropped duplicate row is
        active whenever its kept copy is).
    chebyshev_centre : ndarray, shape (n_regions, ntheta)
        In original θ units.
    chebyshev_radius : ndarray, shape (n_regions,)
        In scaled units (θ̃ in [-1, 1]): the number compared with ``tol``.
    bbox : ndarray, shape (n_regions, 2, ntheta)
        An axis-aligned box containing each region (``bbox[i, 0]`` lower corner, ``[i, 1]``
        upper), original units, slightly padded; used by the point-location tree.
    stats : dict
        ``lps`` (feasibility/least-distance/LP solves), ``qps``, ``candidates`` (active sets
        examined), ``constraints_used`` (rows left after dropping the never-active ones),
        ``licq_failures``, ``thin`` (non-empty candidates thinner than tol), ``empty``,
        ``facet_steps`` (facets crossed by QPs), ``repairs``, ``workers``, ``build_seconds``,
        ``mirrored`` (candidates decided as the mirror image of one evaluated, their regions
        included: :mod:`dipctl.mpqp.symmetry`), and a few more.
    H, F, G, W, S, c : ndarray
        The problem, as given (for re-solving and verification).
    """

    n_regions: int
    nz: int
    ntheta: int
    lower: np.ndarray
    upper: np.ndarray
    tol: float
    A: np.ndarray
    b: np.ndarray
    offsets: np.ndarray
    law_F: np.ndarray
    law_g: np.ndarray
    active: np.ndarray
    chebyshev_centre: np.ndarray
    chebyshev_radius: np.ndarray
    bbox: np.ndarray
    stats: dict
    H: np.ndarray
    F: np.ndarray
    G: np.ndarray
    W: np.ndarray
    S: np.ndarray
    c: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    # -- point location ------------------------------------------------------------------------
    #: Use the search tree from this many regions on.
    TREE_MIN_REGIONS = 64

    def locate(self, theta):
        """Index of the region containing θ (the lowest one on shared facets), -1 outside all.

        Parameters
        ----------
        theta : array_like, shape (ntheta,) or (n, ntheta)

        Returns
        -------
        int or ndarray of int64, shape (n,)
        """
        th = np.asarray(theta, dtype=float)
        single = th.ndim == 1
        th2 = np.atleast_2d(th)
        if th2.shape[1] != self.ntheta:
            raise ValueError(f"theta must have {self.ntheta} columns, got shape {th.shape}")
        if self.n_regions >= self.TREE_MIN_REGIONS:
            idx = self.search_tree().locate(self.A, self.b, self.offsets, th2)
        else:
            idx = _regions.locate_all(self.A, self.b, self.offsets, th2)
        return int(idx[0]) if single else idx

    def evaluate(self, theta):
        """Optimiser z*(θ): shape (nz,) or (n, nz); NaN where θ is in no region."""
        th = np.asarray(theta, dtype=float)
        single = th.ndim == 1
        th2 = np.atleast_2d(th)
        idx = np.atleast_1d(self.locate(th2))
        z = np.full((th2.shape[0], self.nz), np.nan)
        ok = idx >= 0
        if ok.any():
            z[ok] = np.einsum("nij,nj->ni", self.law_F[idx[ok]], th2[ok]) + self.law_g[idx[ok]]
        return z[0] if single else z

    def active_set(self, theta):
        """Active rows of G at θ (the located region's): (m,) or (n, m) bool; all False where θ
        is in no region."""
        th2 = np.atleast_2d(np.asarray(theta, dtype=float))
        idx = np.atleast_1d(self.locate(th2))
        out = np.zeros((th2.shape[0], self.G.shape[0]), dtype=bool)
        out[idx >= 0] = self.active[idx[idx >= 0]]
        return out[0] if np.ndim(theta) == 1 else out

    def value(self, theta):
        """Optimal value ``1/2 z'Hz + (Fθ + c)'z`` at θ: () or (n,); NaN in no region."""
        th2 = np.atleast_2d(np.asarray(theta, dtype=float))
        z = np.atleast_2d(self.evaluate(th2))
        q = th2 @ self.F.T + self.c
        v = 0.5 * np.einsum("ni,ij,nj->n", z, self.H, z) + np.einsum("ni,ni->n", q, z)
        return float(v[0]) if np.ndim(theta) == 1 else v

    def multipliers(self, theta):
        """Lagrange multipliers of the rows of G at θ: (m,) or (n, m); NaN rows in no region.

        From stationarity ``H z + F θ + c + G_A' λ_A = 0`` over the region's active rows (least
        squares: exact where the active rows are independent, the minimum-norm choice at a
        degenerate vertex)."""
        th2 = np.atleast_2d(np.asarray(theta, dtype=float))
        idx = np.atleast_1d(self.locate(th2))
        z = np.atleast_2d(self.evaluate(th2))
        out = np.full((th2.shape[0], self.G.shape[0]), np.nan)
        for k in np.flatnonzero(idx >= 0):
            act = self.active[idx[k]]
            out[k] = 0.0
            if act.any():
                grad = self.H @ z[k] + self.F @ th2[k] + self.c
                out[k, act] = np.linalg.lstsq(self.G[act].T, -grad, rcond=None)[0]
        return out[0] if np.ndim(theta) == 1 else out

    def search_tree(self):
        """The k-d tree over region bounding boxes used by :meth:`locate` (built on first use)."""
        if "tree" not in self._cache:
            bb = self.bbox
            hw = 0.5 * (self.upper - self.lower)
            pad = 2.0 * self.tol * hw  # the location tolerance, in original units, and margin
            self._cache["tree"] = _regions.SearchTree.build(
                bb[:, 0] - pad, bb[:, 1] + pad, self.lower, self.upper
            )
        return self._cache["tree"]

    # -- plain arrays for the cache ------------------------------------------------------------
    def to_arrays(self):
        """All data as plain numpy arrays and Python scalars (keys are stable; for HDF5).

        ``stats`` entries become ``"stats.<name>"`` scalars.
        """
        out = {
            "n_regions": int(self.n_regions),
            "nz": int(self.nz),
            "ntheta": int(self.ntheta),
            "tol": float(self.tol),
        }
        for name in (
            "lower upper A b offsets law_F law_g active chebyshev_centre chebyshev_radius bbox "
            "H F G W S c"
        ).split():
            out[name] = np.asarray(getattr(self, name))
        for k, v in self.stats.items():
            out[f"stats.{k}"] = v
        return out

    @classmethod
    def from_arrays(cls, d):
        """Inverse of :meth:`to_arrays` (accepts numpy scalars / 0-d arrays for the scalars)."""
        stats = {k[len("stats.") :]: _scalar(v) for k, v in d.items() if k.startswith("stats.")}
        arr = {
            name: np.asarray(d[name])
            for name in (
                "lower upper A b offsets law_F law_g active chebyshev_centre chebyshev_radius bbox "
                "H F G W S c"
            ).split()
        }
        arr["offsets"] = arr["offsets"].astype(np.int64)
        arr["active"] = arr["active"].astype(bool)
        return cls(
            n_regions=int(_scalar(d["n_regions"])),
            nz=int(_scalar(d["nz"])),
            ntheta=int(_scalar(d["ntheta"])),
            tol=float(_scalar(d["tol"])),
            stats=stats,
            **arr,
        )


def _scalar(v):
    v = np.asarray(v)
    if v.ndim == 0:
        v = v.item()
    if isinstance(v, bytes):
        v = v.decode()
    return v
