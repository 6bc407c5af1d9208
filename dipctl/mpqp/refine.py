"""The coverage refinement (``solve_mpqp(coverage=...)``): seeded batches of uniform parameters
measure the partition's coverage of the feasible ones, and each sampled feasible parameter that
no region holds seeds the region of its optimal active set, kept however thin, until the
measured coverage meets the target (or the time or region limit stops it).

Why from samples: after the walk at ``tol`` the states in no region lie in genuine slivers
(thinner than ``tol``; ~100,000 of them on the full both-constraints problem, most far thinner
than the few that hold the missing states). Lowering ``tol`` pays for all of them; a uniform
sample finds the slivers in proportion to the feasible states they hold, so each region it
adds is one that the coverage needed, and the kept regions of the walk are untouched.
"""

from __future__ import annotations

import functools
import itertools
import math
import time

import numpy as np

from dipctl.mpqp.candidate import _KEPT, _LEX, _THIN, _lex_alternatives
from dipctl.mpqp.cover import _COVER_MIN_RADIUS
from dipctl.mpqp.held import _held, _held_by, _index, _indexed
from dipctl.mpqp.symmetry import _one_of_each_pair
from dipctl.mpqp.walk import _step_active_masks, _step_active_set, _task

#: Uniform parameters per batch (each costs one QP, ~20-50 µs; a batch is measured, then seeds).
_BATCH = 8192
#: The search's running estimate rests on at least this many sampled feasible parameters
#: measured before any region was seeded from them (or 3 / (1 - target), whichever is larger,
#: capped at _WINDOW_MAX): 3 misses in 30,000 for a target of 99.99 %.
_WINDOW_MIN = 2000
_WINDOW_MAX = 200_000
#: Parameters drawn without a feasible one after which the search gives up.
_EMPTY_DRAWS = 64 * _BATCH
#: The fixed sample of the box the index of the regions is made on (see _index): its size
#: before the filters (about a quarter passes on both-constraints-case1).
_INDEX_SAMPLES = 8192
#: The index is remade when more than this share of a batch's feasible samples were found in
#: a region only after their QP (regions added since it was made hold them).
_STALE = 0.25


def _window(target):
    """Feasible samples the estimate needs for ``target`` (see _WINDOW_MIN)."""
    if target >= 1.0:
        return _WINDOW_MAX
    return int(min(_WINDOW_MAX, max(_WINDOW_MIN, math.ceil(3.0 / (1.0 - target)))))


def _refine(nrm, counter, limits, t0, state, fin, pool, target, seed, tol):
    """Seed regions from uncovered sampled parameters until the coverage ``target`` is met.

    Two kinds of batch of ``_BATCH`` uniform parameters of the scaled box, each measured by
    :func:`_batches` (one QP per parameter, in ``pool``'s workers, unless the walk's
    border facets or the index of the regions settle it):

    - the *search* (seeded by ``seed``; a stream of its own, independent of the repair samples
      and of :func:`~dipctl.mpqp.check.check_partition`): each distinct optimal active set
      among a batch's misses is evaluated with the thinness threshold of the cover pass
      (:data:`~dipctl.mpqp.cover._COVER_MIN_RADIUS`) and kept, and, for a target above
      _STEP_ABOVE, the candidates across its facets are tried at a tenth of the walk's
      ``tol`` (:meth:`_Measure.seed`). Its running
      share covered, over the most recent batches holding :func:`_window` feasible
      parameters, only says when to confirm (:func:`_met`): it is optimistic where it is read,
      because it is read after every batch and the first lucky window stops it. On
      both-constraints-case1 with a 99.9 % target it said 99.955 % where two independent
      samples of 40,000 states then found 99.889 and 99.899 %.
    - the *confirmation* (:func:`_confirm`; fresh streams): the partition frozen, a fixed
      number of feasible parameters (:func:`_confirm_size`); the target is met when the
      one-sided 95 % Clopper-Pearson lower bound of the share covered reaches it. If it does
      not, its misses seed regions too and the search goes on.

    It stops when a confirmation passes ("met"), when a window's misses could not be given a
    region (lower-dimensional slivers, or rounding on a shared facet: "stalled"), or at the
    ``limits`` ("time_limit", "max_regions": it stops there and says so, it does not raise).

    Returns a dict for the stats: ``coverage_target``, ``coverage_estimate`` and
    ``coverage_estimate_samples`` (the share covered and the feasible parameters behind it:
    the last measurement, a confirmation's or the search's window), ``coverage_lower``
    (its 95 % lower bound), ``coverage_confirmed`` (whether the estimate is a confirmation's),
    ``coverage_met``, ``refine_added`` (regions added), ``refine_neighbours_added`` (of them,
    those found by the step from a seeded region), ``refine_samples`` (parameters drawn),
    ``refine_qp_samples`` (of them, those that needed a QP), ``refine_confirmations``,
    ``refine_stopped`` ("met", "stalled", "time_limit" or "max_regions"), ``refine_trace``
    (per batch: seconds since the build began, the estimate then, its feasible samples,
    regions).
    """
    max_regions, time_limit, progress = limits
    n = nrm.E.shape[1]
    rng = np.random.default_rng([int(seed), 14])
    need = _window(target)
    size, allowed = _confirm_size(target)
    meas = _Measure(nrm, counter, pool, fin, state, _outer(state.get("boundary", ()), counter, n),
                    tol, None if time_limit is None else t0 + time_limit,
                    step=target > _STEP_ABOVE)
    history = []  # (feasible, misses, added) per search batch since the last confirmation
    trace = []  # (seconds since the build began, estimate, its feasible samples, regions)
    stopped = None
    estimate = (0, 0, False)  # (feasible, misses, from a confirmation)
    confirmations = 0

    def limit_hit():
        if progress is not None:
            progress(len(fin.r), 0, time.perf_counter() - t0)
        if meas.past_deadline():
            return "time_limit"
        if max_regions is not None and len(fin.r) > max_regions:
            return "max_regions"
        return None

    search = _batches(meas, rng, n)
    while stopped is None:
        try:
            feasible, missed = next(search)
            misses = sum(len(xs) for xs in missed.values())
            added = meas.seed(missed)
            history.append((feasible, misses, added))
            win_f = win_m = win_a = 0
            for f, m_, a in reversed(history):  # the running estimate: the last `need`
                win_f, win_m, win_a = win_f + f, win_m + m_, win_a + a
                if win_f >= need:
                    break
            estimate = (win_f, win_m, False)
            trace.append(_trace_row(t0, estimate, fin))
            if allowed >= 0 and _met(history, target):
                confirmations += 1
                f, m_, missed, stopped = _confirm(meas, seed, confirmations, n, size, allowed,
                                                  limit_hit, trace, t0)
                if f:
                    estimate = (f, m_, True)
                if stopped is None:
                    history = []
                    meas.seed(missed)  # (its misses are spent: the next one draws afresh)
            elif win_f >= need and win_m and not win_a:
                stopped = "stalled"
            elif not meas.feasible and meas.drawn >= _EMPTY_DRAWS:
                stopped = "stalled"  # (a feasible set of no volume: no sample will ever count)
        except _Stop:  # (the time limit, inside a batch; the regions added so far stay)
            stopped = "time_limit"
        if stopped is None:
            stopped = limit_hit()
    f, m_, confirmed = estimate
    state["refine_added"] = meas.added
    return {
        "coverage_target": float(target),
        "coverage_estimate": 1.0 - m_ / f if f else None,
        "coverage_estimate_samples": int(f),
        "coverage_lower": _lower_bound(f, m_) if f else None,
        "coverage_confirmed": bool(confirmed),
        "coverage_met": stopped == "met",
        "refine_added": int(meas.added),
        "refine_neighbours_added": int(meas.neighbours_added),
        "refine_samples": int(meas.drawn),
        "refine_qp_samples": int(meas.qp_samples),
        "refine_confirmations": int(confirmations),
        "refine_stopped": stopped,
        "refine_trace": trace,
    }


def _trace_row(t0, estimate, fin):
    f, m_, _ = estimate
    return (time.perf_counter() - t0, 1.0 - m_ / f if f else None, int(f), len(fin.r))


def _confirm(meas, seed, k, n, size, allowed, limit_hit, trace, t0):
    """The ``k``-th confirmation: the partition frozen, batches of a fresh stream until
    ``size`` feasible parameters are measured; it passes if at most ``allowed`` of them are
    missed (:func:`_confirm_size`), and gives up as soon as more are (that cannot make a
    pass more likely, so it does not weaken the bound), or at a limit.

    Returns (feasible, misses, {mask: [missed parameters]}, "met" or a limit's name or None)."""
    batches = _batches(meas, np.random.default_rng([int(seed), 15, int(k)]), n)
    f = m_ = 0
    missed_all = {}
    while True:
        try:
            feasible, missed = next(batches)
        except _Stop:  # (the frozen partition's share so far is still an honest measurement)
            return f, m_, missed_all, "time_limit"
        f += feasible
        m_ += sum(len(xs) for xs in missed.values())
        for mk, xs in missed.items():
            missed_all.setdefault(mk, []).extend(xs)
        trace.append(_trace_row(t0, (f, m_, True), meas.fin))
        if m_ > allowed:
            return f, m_, missed_all, None
        if f >= size:
            return f, m_, missed_all, "met"
        hit = limit_hit()
        if hit:
            return f, m_, missed_all, hit


def _batches(meas, rng, n):
    """(feasible, {mask: [missed parameters]}) of one batch of ``_BATCH`` uniform parameters
    of ``rng`` after another (:meth:`_Measure.measure`), without end.

    (Session 12 started the next batch, whose QPs then ran in the workers, before this one was
    seeded. With the index (:func:`~dipctl.mpqp.held._index`) a batch has a few QPs, and its
    index search, in a thread of its own alongside the seeding, gained nothing measurable: the
    cores are busy. So the batches are measured in turn.)"""
    while True:
        yield meas.measure(rng.uniform(-1.0, 1.0, size=(_BATCH, n)))


#: The local tolerance of the step from a seeded region (:meth:`_Measure.seed`), relative to
#: the walk's: 1e-4 for the both-constraints scenarios' 1e-3 (1e-5 kept 2,234 more regions in
#: the same 120 s, and covered the same).
_LOCAL_TOL = 0.1
#: The step is taken only for coverage targets above this. It pays where a miss is costly to
#: find by sampling: on both-constraints-case1 to 99.99 % it was met in 50-75 s with the step
#: (16,657 regions) and in 287 s without (10,405 regions, 32 MB). To 99.9 % a miss costs a
#: tenth of that, and the step's many small regions cost more than they save: without it,
#: 2,697 regions (7.6 MB, 99.940 % of an independent 200,000-state sample) in 35.1 s, against
#: 8,125 (25.3 MB, 99.955 %) in 42.2 s, the same run. (When a sample cost a QP, session 11,
#: the step won there too: 41.9 s against 71.4 s.)
_STEP_ABOVE = 0.999

#: Feasible parameters a confirmation measures: 20 / (1 - target) (a pass then allows 12
#: misses, 0.6 of what the target allows; a partition missing half of that passes ~4 times in
#: 5), at most _CONFIRM_MAX. With 10 / (1 - target) (4 misses, 0.4 of the target's) the
#: refinement of both-constraints-case1 to 99.99 % took 382 s and 11 confirmations, each
#: failing by a few misses; with 20, 225 s and 2.
_CONFIRM_SCALE = 20.0
_CONFIRM_MAX = 2_000_000
#: One-sided confidence of the confirmation's lower bound.
_CONFIDENCE = 0.95


def _lower_bound(feasible, misses):
    """The one-sided Clopper-Pearson lower bound, at ``_CONFIDENCE``, of the share covered
    when ``misses`` of ``feasible`` sampled feasible parameters were in no region."""
    # (the beta distribution's quantile; scipy.special, not scipy.stats: that import alone
    # takes ~0.5 s, longer than a small build)
    from scipy.special import betaincinv

    if misses >= feasible:
        return 0.0
    return float(betaincinv(feasible - misses, misses + 1, 1.0 - _CONFIDENCE))


def _confirm_size(target):
    """(feasible parameters a confirmation measures, the most misses a pass allows) for
    ``target``; -1 allowed where no confirmation of at most _CONFIRM_MAX can pass (target 1)."""
    if target >= 1.0:
        return _CONFIRM_MAX, -1
    size = int(min(_CONFIRM_MAX, math.ceil(_CONFIRM_SCALE / (1.0 - target))))
    allowed = -1
    while allowed + 1 < size and _lower_bound(size, allowed + 1) >= target:
        allowed += 1
    return size, allowed


class _Stop(Exception):
    """The time limit passed inside a batch (raised by :meth:`_Measure.check`; :func:`_refine`
    stops there, keeping the regions already added)."""


class _Measure:
    """The measurement of sampled parameters against the partition being refined, and the
    seeding of regions from its misses; holds what batches share (the border, the index of
    the regions, the active sets' regions) and the counts for the stats."""

    def __init__(self, nrm, counter, pool, fin, state, outer, tol, deadline=None, step=True):
        self.nrm, self.counter, self.pool, self.fin, self.state = nrm, counter, pool, fin, state
        self.step = step  # (whether seed steps across a seeded region's facets: _STEP_ABOVE)
        self.deadline = deadline  # (time.perf_counter() seconds, or None)
        self.local_tol = tol * _LOCAL_TOL
        self.tried = set()  # candidates evaluated at the local tolerance
        n = nrm.E.shape[1]
        self.outer = _Screened(*outer, n)
        self.region_of = {sum(1 << i for i in act): k for k, act in enumerate(fin.acts)}
        # The index of the regions (made at the first batch, remade when stale: see measure,
        # ordering the rows of only the regions added since),
        # and the fixed sample of the box it is made on, as the batches are filtered.
        self.index, self.stale = None, False
        train = np.random.default_rng(17).uniform(-1.0, 1.0, size=(_INDEX_SAMPLES, n))
        if len(nrm.t):
            train = train[np.all(train @ nrm.T.T <= nrm.t, axis=1)]
        self.train = train[self.outer.holds(train)]
        self.drawn = self.feasible = self.qp_samples = self.added = self.neighbours_added = 0

    def past_deadline(self):
        return self.deadline is not None and time.perf_counter() > self.deadline

    def check(self):
        """Raise :class:`_Stop` past the deadline: called for every result of a batch and
        while one is awaited, so that a time limit stops the refinement within about a
        second even in the middle of a batch's QPs or of a seed's step."""
        if self.past_deadline():
            raise _Stop

    def measure(self, th):
        """Measure the scaled parameters ``th`` (q, n), a batch: infeasible parameters (a
        parameter-only row fails, beyond the walk's border facets (:func:`_outer`), or the QP
        says so) do not count; a feasible one is covered when a region holds it: the first the
        index of the regions tries that does (no QP), or else, after its QP, the region of
        its optimal active set or any region. Returns (feasible, {mask: [missed parameters]})."""
        from dipctl.regions import LOCATE_EPS

        nrm, fin = self.nrm, self.fin
        drawn = len(th)
        if len(nrm.t):
            th = th[np.all(th @ nrm.T.T <= nrm.t, axis=1)]
        th = th[self.outer.holds(th)]
        # Nearly every sample lies in a region already, most in one of a few large ones: the
        # index finds those with no QP (see _index).
        if self.index is None or self.stale:
            self.index = _index(fin, self.train, LOCATE_EPS, compiled=True,
                                previous=self.index, check=self.check)
            self.stale = False
        where = _indexed(self.index, th, LOCATE_EPS)
        # (the QPs of the samples the index does not place: a few a batch, sent to the
        # workers at once, or solved here if fewer than the pool's smallest round)
        ask = th[where < 0]
        results = self.pool.map(_step_active_masks, ask, self.check, cheap=True, batched=True)
        self.drawn += drawn
        self.qp_samples += len(ask)
        self.counter.qps += len(ask)  # (one QP each: they meet the parameter-only rows)
        masks = []
        for got in iter(lambda: list(itertools.islice(results, 256)), []):
            self.check()  # (and while a result is awaited: see _Pool.map)
            masks += got
        feasible = int(np.sum(where >= 0))
        missed = {}
        # A feasible one is tested against the region of its active set first (all at once),
        # and only if that does not hold it against every region whose bounding box does.
        # (-2: infeasible; -1: an active set with no region yet)
        region_of = self.region_of
        ks = np.array([-2 if mk is None else region_of.get(mk, -1) for mk in masks],
                      dtype=np.int64)
        feas = np.flatnonzero(ks > -2)
        xs = ask[feas]
        got = _held_by(fin, xs, ks[feas], LOCATE_EPS, compiled=True)
        lost = np.flatnonzero(got < 0)
        if len(lost):
            got[lost] = _held(fin, fin.bboxes(), xs[lost], LOCATE_EPS, compiled=True)
        feasible += len(feas)
        for i in np.flatnonzero(got < 0):
            missed.setdefault(masks[feas[i]], []).append(xs[i])
        if np.sum(got >= 0) > _STALE * feasible:
            self.stale = True  # (remade for the next batch, with the regions added since)
        self.feasible += feasible
        return feasible, missed

    def seed(self, missed):
        """Give each active set of ``missed`` ({mask: [parameters]}) its region, kept however
        thin (as the cover pass does), and then (if ``self.step``: a target above
        _STEP_ABOVE) walk one step from each region so added: the
        candidates across its facets that no region holds yet are evaluated at the local
        tolerance (``tol`` x :data:`_LOCAL_TOL`), and kept if at least that thick. Slivers
        come in clusters (a thin region has 43-151 thin neighbours on both-constraints-case1),
        so a sampled miss points at more missing states than its own region holds. There,
        in the same 120 s, an independent 200,000-state sample found 99.944 % covered with
        the step (6,582 regions) against 99.916 % without it (2,136): a third fewer misses.
        Each neighbour holds little (stepping across only the 2 or 4 facets nearest the
        sample gave 99.920 and 99.924 %), so the step costs regions and file size
        (35 MB against 7.7 MB) for coverage per second. On a symmetric problem
        (``state["mirror"]``, :mod:`dipctl.mpqp.symmetry`) each candidate decided brings its
        mirror image's verdict, and each region its mirror region, for no solve; of two
        candidates that mirror each other only the first is evaluated. Returns the regions
        added."""
        visited, mirror = self.state["visited"], self.state["mirror"]
        todo = _one_of_each_pair(mirror, [mk for mk in missed if visited.get(mk) != _KEPT])
        before = self.added
        for step, tol in enumerate((_COVER_MIN_RADIUS, self.local_tol)):
            nxt = {}  # the step's candidates, in the order found (a dict as an ordered set)
            # (the step's regions are not stepped from: their facets' neighbours are not needed;
            # without the step (see _STEP_ABOVE) only a rejected seed's pivots are tried)
            task = functools.partial(_task, tol=tol, facets=step == 0 and self.step)
            for mask, status, region, lps, qps in self.pool.map(task, todo, self.check):
                self.check()
                self.counter.lps += lps
                self.counter.qps += qps
                pairs = [(mask, region)]
                if mirror is not None and (twin := mirror.mask(mask)) != mask:
                    # (the mirror image has the same status; its region, the mirror region)
                    pairs.append((twin, None if region is None else mirror.region(region)))
                for image, (mk, reg) in enumerate(pairs):
                    self.state["candidates"] += 1
                    self.state["mirrored"] += image
                    if reg is None:
                        visited.setdefault(mk, status)
                        if status == _LEX and step == 0:
                            # (a degenerate vertex: the basis the lexicographic rule keeps is
                            # a pivot away; tried with the step's candidates)
                            for cm in _lex_alternatives(self.nrm, mk):
                                if visited.get(cm) in (None, _THIN) and cm not in self.tried:
                                    nxt.setdefault(cm)
                        continue
                    if visited.get(mk) == _KEPT:
                        continue  # (a mirror image kept before)
                    act_r, Rm, rm, cc, rad, bbox, law, facets = reg
                    self.fin.add(Rm, rm, act_r, bbox, cc, rad, law)
                    k = len(self.fin.acts) - 1
                    self.region_of[mk] = k
                    visited[mk] = _KEPT
                    self.added += 1  # (counted at once: a time limit may stop the loop here)
                    self.neighbours_added += step
                    if step == 0:
                        for cands, _pt, _dr, _reach, _q in facets:
                            for cm in cands:
                                if visited.get(cm) in (None, _THIN) and cm not in self.tried:
                                    nxt.setdefault(cm)
            # (a candidate seeded in this batch may also lie across another seed's facet: it
            # is kept by now, and must not be added twice)
            todo = _one_of_each_pair(mirror, [mk for mk in nxt if visited.get(mk) != _KEPT])
            self.tried.update(todo)
            if mirror is not None:
                self.tried.update(mirror.mask(mk) for mk in todo)
        return self.added - before


#: A parameter beyond a border facet by more than this (scaled units) is infeasible with no QP;
#: those closer get their QP (the facet rows are exact to rounding, ~1e-12).
_OUTER_EPS = 1e-7
#: How far beyond a border facet the one QP that confirms it is solved (scaled units).
_OUTER_STEP = 1e-6


#: The outer bound's rows that every sample is tested against, at most (see _Screened).
_SCREEN_MAX = 64
#: The sizes of the fixed samples of the box they are picked on, in turn (see _Screened).
_SCREEN_SAMPLES = (4096, 16384, 65536)
#: The share of the samples they let through that the other rows reject above which the
#: others are tested too (see _Screened).
_SCREEN_LEAK = 0.01


class _Screened:
    """The outer bound ``B θ̃ ≤ b + _OUTER_EPS`` (:func:`_outer`) as the samples are tested
    against it: first a few of its rows, which on fixed samples of the box reject nearly
    every sample that some row rejects, picked greedily (the row rejecting most of those
    left first) on a sample of 4,096, then on larger fresh ones, of which only the samples
    the rows picked so far let through are tested (a bounded product: _SCREEN_SAMPLES).

    Any subset of the rows is an outer bound too: a sample the few let through beyond the
    bound only gets the QP that then says it is infeasible, so it is not counted, and the
    partition is the same. So the other rows are tested too (on the samples the few let
    through: the same answers as every row) only where the few let through more than
    _SCREEN_LEAK of them that the others reject, on the largest fixed sample. On
    both-constraints-case1 the bound has 1,124 rows; 46 of them let through 0.14 % more than
    all of them (3 QPs a batch), at ~1 ms a batch against ~4 ms for testing every row after
    the first 13 (and ~25 ms for every row on every sample), in the build's own process."""

    def __init__(self, B, b, n):
        b = b + _OUTER_EPS
        rng = np.random.default_rng(16)
        picked = []
        for size in _SCREEN_SAMPLES:
            th = rng.uniform(-1.0, 1.0, size=(size, n))
            th = th[np.all(th @ B[picked].T <= b[picked], axis=1)]
            # (samples, rows): which rows reject which samples; the products a few hundred
            # samples at a time (4,096 at once took 37 MB on both-constraints-case1)
            out = np.concatenate([th[i : i + 512] @ B.T > b for i in range(0, len(th), 512)]
                                 + [np.zeros((0, len(b)), dtype=bool)])
            rejected = out.any(axis=1)  # (by some row)
            left = rejected.copy()  # (by some row, not yet by one picked)
            while left.any() and len(picked) < _SCREEN_MAX:
                j = int(np.argmax(out[left].sum(axis=0)))
                picked.append(j)
                left &= ~out[:, j]
        # (on the largest sample: of the samples the rows picked let through, the share that
        # another row rejects)
        leak = left.sum() / max(1, len(th) - (rejected & ~left).sum())
        self.Bt, self.b = np.ascontiguousarray(B[picked].T), b[picked]  # (n, k), (k,)
        self.rest = (np.ascontiguousarray(B.T), b) if leak > _SCREEN_LEAK else None

    def holds(self, th):
        """(q,) bool: whether each sample of ``th`` (q, n) meets the rows tested."""
        out = np.all(th @ self.Bt <= self.b, axis=1)
        if self.rest is not None:
            keep = np.flatnonzero(out)
            out[keep] = np.all(th[keep] @ self.rest[0] <= self.rest[1], axis=1)
        return out


def _outer(boundary, counter, n):
    """An outer bound ``B θ̃ ≤ b`` (shapes (k, n), (k,)) of the QP's feasible parameters, from the
    facets of kept regions that bound the feasible set (``boundary``: (row, rhs, point) from the
    walk; :func:`~dipctl.mpqp.candidate._neighbours` names no region beyond them).

    The feasible set is convex, so the hyperplane of such a facet supports it. Each distinct
    row (to 1e-9) is still confirmed by one QP just beyond its facet's point, and dropped if
    that is feasible (a degenerate facet): the bound then rests on a QP, not on theory alone.
    """
    rows, seen = [], set()
    for row, rhs, pt in boundary:
        key = tuple(np.round(np.append(row, rhs), 9))
        if key in seen:
            continue
        seen.add(key)
        x = pt + (rhs - row @ pt + _OUTER_STEP) * row
        if np.any(np.abs(x) > 1.0):
            continue  # (beyond the box: nothing to confirm it with, and no sample goes there)
        mask, lps, qps = _step_active_set(x)
        counter.lps += lps
        counter.qps += qps
        if mask is None:
            rows.append(np.append(row, rhs))
    if not rows:
        return np.zeros((0, n)), np.zeros(0)
    A = np.asarray(rows)
    return A[:, :n], A[:, n]


def _met(history, target):
    """Whether the most recent search batches of ``history`` ((feasible, misses, added) each)
    are worth a confirmation: some window of them, newest first, in which
    misses + 3 <= (1 - target) x feasible (the rule of three: no miss among 3 / (1 - target)
    states). Read after every batch, this is only a trigger: with a 99.9 % target it fired at
    99.955 % on a partition covering 99.89 %, which is why :func:`_confirm` decides."""
    f_sum = m_sum = 0
    for f, m_, _a in reversed(history):
        f_sum, m_sum = f_sum + f, m_sum + m_
        if m_sum + 3 <= (1.0 - target) * f_sum * (1.0 + 1e-9):  # (1 - 0.9999 < 1e-4 in floats)
            return True
        if f_sum >= _WINDOW_MAX:
            return False
    return False
