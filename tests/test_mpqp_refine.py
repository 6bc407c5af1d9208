"""Tests of the coverage refinement (``solve_mpqp(coverage=...)``, dipctl.mpqp.refine) and of
the scenario's ``regions.coverage``.

The problem is solvable by hand: min ½z² s.t. z ≥ θ, z ≥ 2θ - w over θ in [-1, 1], so
z*(θ) = max(0, θ, 2θ - w): three regions, [-1, 0] (nothing active), [0, w] (the first row) and
[w, 1] (the second). With w = 1e-3 the middle one has a Chebyshev radius of 5e-4, below the
tolerance 1e-3, so the walk drops it; the refinement must find it from the samples.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dipctl.mpqp import AccuracyWarning, solve_mpqp
from dipctl.scenario import parse_scenario

W_SLIVER = 1e-3


def _problem(w=W_SLIVER):
    H = np.array([[1.0]])
    F = np.zeros((1, 1))
    G = np.array([[-1.0], [-1.0]])
    W = np.array([0.0, w])
    S = np.array([[-1.0], [-2.0]])
    return H, F, G, W, S, np.array([-1.0]), np.array([1.0])


def _z(part, th):
    return part.evaluate(np.array([[th]]))[0, 0]


def test_walk_drops_the_sliver_and_the_target_brings_it_back():
    H, F, G, W, S, lo, hi = _problem()
    plain = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1)
    assert plain.n_regions == 2
    assert np.isnan(_z(plain, 0.5 * W_SLIVER))  # in the dropped sliver
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.9999)
    assert part.n_regions == 3
    assert part.stats["coverage_met"] is True
    assert part.stats["refine_added"] == 1
    assert part.stats["coverage_estimate"] >= 0.9999
    # The sliver's law is the hand solution z = θ, and the two wide regions are unchanged.
    for th, z in ((0.25 * W_SLIVER, 0.25 * W_SLIVER), (0.75 * W_SLIVER, 0.75 * W_SLIVER),
                  (-0.5, 0.0), (0.5, 1.0 - W_SLIVER)):
        assert _z(part, th) == pytest.approx(z, abs=1e-12)
    old = {r.tobytes() for r in plain.active}
    assert old <= {r.tobytes() for r in part.active}


def test_target_met_by_the_walk_adds_nothing():
    # A sliver of w = 1e-5 holds 5e-6 of the box: a target of 99.9 % is met without it.
    H, F, G, W, S, lo, hi = _problem(1e-5)
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    assert part.stats["coverage_met"] is True
    assert part.n_regions == 2


def test_time_limit_stops_the_refinement_with_a_warning():
    # A target of 100 % needs 200,000 sampled feasible states without a miss: far more than
    # the time limit allows, so the build stops there, keeps what it found and says so.
    H, F, G, W, S, lo, hi = _problem()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=1.0,
                          time_limit=2.0)  # (the limit now cuts batches: room for the first)
    assert part.stats["coverage_met"] is False
    assert part.n_regions == 3  # the sliver was found in the first batch
    msgs = [str(w.message) for w in caught if issubclass(w.category, AccuracyWarning)]
    assert any("coverage target 100 % was not met" in m and "stopped: time_limit" in m
               for m in msgs)


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5])
def test_coverage_out_of_range_is_refused(bad):
    H, F, G, W, S, lo, hi = _problem()
    with pytest.raises(ValueError, match="coverage"):
        solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=bad)


def test_scenario_regions_coverage():
    assert parse_scenario("name: a\nregions: {coverage: 0.9999}\n").regions.coverage == 0.9999
    assert parse_scenario("name: a\n").regions.coverage is None
    assert parse_scenario("name: a\nregions: {coverage: 1}\n").regions.coverage == 1
    for bad in ("0", "1.5", "-0.5"):
        with pytest.raises(ValueError, match="coverage"):
            parse_scenario(f"name: a\nregions: {{coverage: {bad}}}\n")


def test_stopping_rule_is_the_rule_of_three():
    from dipctl.mpqp.refine import _met

    assert _met([(30_000, 0, 0)], 0.9999)
    assert not _met([(29_999, 0, 0)], 0.9999)
    assert _met([(40_000, 1, 0)], 0.9999)  # 1 + 3 <= 4
    assert not _met([(30_000, 2, 0)], 0.9999)  # an estimate of 99.993 % is not enough
    # Newest first: a clean recent window counts even after bad early batches ...
    assert _met([(8192, 9, 1)] + [(8192, 0, 0)] * 4, 0.9999)
    # ... but a lucky short streak does not (the window must hold 3 / (1 - target) states).
    assert not _met([(8192, 4, 1)] * 3 + [(8192, 0, 0)] * 3, 0.9999)
    assert not _met([(10 ** 6, 0, 0)], 1.0)


def test_a_partition_built_to_a_target_is_cached_and_read_back(tmp_path):
    # The target is part of the cache key, and the file's own check recomputes that key.
    from dipctl.explicit import build_partition
    from dipctl.scenario import load_scenario

    sc = load_scenario("paper-case1")
    sc = sc.model_copy(update={"regions": sc.regions.model_copy(update={"coverage": 0.999})})
    first = build_partition(sc, tmp_path)
    again = build_partition(sc, tmp_path)
    plain = build_partition(load_scenario("paper-case1"), tmp_path)
    assert not first.cache_hit and again.cache_hit
    stats = again.partition.stats
    assert stats["coverage_met"] and stats["coverage_target"] == 0.999
    assert plain.key != first.key


def _bounded_problem():
    """min ½z² s.t. z ≥ θ1 and z ≤ -1 - θ1 (θ2 not in the problem) over θ in [-1, 1]²: feasible
    iff θ1 ≤ -1/2, so the feasible set's border is the line θ1 = -1/2 inside the box, and 3/4
    of the box is infeasible; the law is z = -1 - θ1 there (the second row active)."""
    H = np.array([[1.0]])
    F = np.zeros((1, 2))
    G = np.array([[-1.0], [1.0]])
    W = np.array([0.0, -1.0])
    S = np.array([[-1.0, 0.0], [-1.0, 0.0]])
    return H, F, G, W, S, -np.ones(2), np.ones(2)


def test_the_outer_bound_is_the_feasible_sets_border(monkeypatch):
    # The walk names the facet θ1 = -1/2 of the region as bounding the feasible set;
    # the refinement's outer bound is that line, so samples beyond it cost no QP.
    import dipctl.mpqp.refine as refine

    seen = {}
    real = refine._outer

    def spy(boundary, counter, n):
        seen["bound"] = real(boundary, counter, n)
        return seen["bound"]

    monkeypatch.setattr(refine, "_outer", spy)
    H, F, G, W, S, lo, hi = _bounded_problem()
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    B, b = seen["bound"]
    assert part.stats["coverage_met"]
    assert B.shape == (1, 2)
    np.testing.assert_allclose(B[0], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(b, [-0.5], atol=1e-12)
    assert part.evaluate(np.array([[-0.75, 0.3]]))[0, 0] == pytest.approx(-0.25, abs=1e-12)
    # Without the bound every sample gets a QP: 3/4 of the box is infeasible here, so the
    # refinement's QPs drop by about that share with it.
    monkeypatch.setattr(refine, "_outer", lambda boundary, counter, n: (np.zeros((0, n)),
                                                                          np.zeros(0)))
    plain = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    assert plain.stats["coverage_met"] and plain.n_regions == part.n_regions
    assert part.stats["refine_samples"] == plain.stats["refine_samples"]
    assert part.stats["qps"] < 0.5 * plain.stats["qps"]


def test_a_border_row_that_cuts_feasible_parameters_is_not_used():
    # A facet wrongly reported as bounding the feasible set (θ1 ≤ -3/4 cuts the feasible
    # states -3/4 < θ1 ≤ -1/2) fails its confirming QP and is left out of the outer bound.
    from dipctl.mpqp.lp import _Counter
    from dipctl.mpqp.normalise import _normalise
    from dipctl.mpqp.refine import _outer
    from dipctl.mpqp.walk import _TASK

    H, F, G, W, S, lo, hi = _bounded_problem()
    _TASK.update(nrm=_normalise(H, F, G, W, S, np.zeros(1), lo, hi))
    try:
        row = np.array([1.0, 0.0])
        good = (row, -0.5, np.array([-0.5, 0.3]))
        bad = (row, -0.75, np.array([-0.75, 0.3]))
        B, b = _outer([good, bad, good], _Counter(), 2)
    finally:
        _TASK.clear()
    np.testing.assert_allclose(b, [-0.5])
    assert B.shape == (1, 2)


def test_the_index_finds_only_regions_that_hold_the_point():
    # Two regions of the box [-1, 1]²: x ≤ 0 and x ≥ 0.1 (a gap between them), held by a
    # quarter and by 45 % of the fixed sample: the second is tried first. A point in the gap
    # gets -1 (its QP decides), with and without the compiled loop.
    from dipctl.mpqp.finalise import _Finalised
    from dipctl.mpqp.held import _index, _indexed

    fin = _Finalised(2)
    fin.add(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.0, 0.5]), [],
            np.array([[-0.5, -1.0], [0.0, 1.0]]), np.array([-0.25, 0.0]), 0.25, None)
    fin.add(np.array([[-1.0, 0.0]]), np.array([-0.1]), [],
            np.array([[0.1, -1.0], [1.0, 1.0]]), np.array([0.5, 0.0]), 0.4, None)
    rng = np.random.default_rng(3)
    index = _index(fin, rng.uniform(-1.0, 1.0, size=(2000, 2)), 0.0)
    assert list(index.regions) == [1, 0]
    th = rng.uniform(-1.0, 1.0, size=(2000, 2))
    got = _indexed(index, th, 0.0)
    want = np.where((th[:, 0] <= 0.0) & (th[:, 0] >= -0.5), 0, np.where(th[:, 0] >= 0.1, 1, -1))
    np.testing.assert_array_equal(got, want)
    assert (got == -1).any() and (got == 0).any() and (got == 1).any()


def test_the_confirmations_lower_bound_is_clopper_pearson():
    # Independent reference: the bound p is where P(at most m misses | miss rate 1 - p) = 5 %.
    from scipy.stats import binom

    from dipctl.mpqp.refine import _confirm_size, _lower_bound

    for f, m in ((30_000, 0), (10_000, 4), (2_500, 11)):
        low = _lower_bound(f, m)
        assert binom.cdf(m, f, 1.0 - low) == pytest.approx(0.05, rel=1e-6)
    assert _lower_bound(30_000, 0) == pytest.approx(0.05 ** (1 / 30_000), rel=1e-12)
    assert _lower_bound(5, 5) == 0.0
    size, allowed = _confirm_size(0.999)
    assert size == 20_000 and allowed == 12  # 20 / (1 - target) states carry 12 misses
    assert _lower_bound(size, allowed) >= 0.999 > _lower_bound(size, allowed + 1)
    assert _confirm_size(1.0)[1] == -1  # a target of 100 % is never confirmed


class _FakeMeasure:
    """Batches of 1,000 feasible parameters with the given misses each (one active set)."""

    def __init__(self, misses):
        self.misses, self.fin = list(misses), type("F", (), {"r": []})()

    def measure(self, th):
        m = self.misses.pop(0)
        return 1000, ({7: [th[0]] * m} if m else {})


@pytest.mark.parametrize(("misses", "want"), [
    ([0] * 10, ("met", 10_000, 0)),
    ([1, 0, 1, 0, 1, 0, 1, 0, 0, 0], ("met", 10_000, 4)),  # the most a pass allows
    ([1, 0, 1, 0, 1, 0, 1, 0, 1, 0], (None, 9_000, 5)),  # one more fails, as soon as seen
    ([5] + [0] * 9, (None, 1_000, 5)),
])
def test_a_confirmation_passes_only_on_few_enough_misses(misses, want):
    from dipctl.mpqp.refine import _confirm

    f, m, missed, stopped = _confirm(_FakeMeasure(misses), 0, 1, 2, 10_000, 4,
                                     lambda: None, [], 0.0)
    assert (stopped, f, m) == want
    assert sum(len(xs) for xs in missed.values()) == m


def test_a_lucky_search_is_not_reported_as_met(monkeypatch):
    # Break the search: it never adds a region, and its trigger fires after every batch. The
    # walk's partition misses the sliver (~1e-3 of the box), so every confirmation (100,000
    # states for 99.99 %, of which ~100 fall in the sliver) must fail, and the build must stop
    # at its time limit saying the target was not met, with the honest estimate.
    import dipctl.mpqp.refine as refine

    monkeypatch.setattr(refine, "_met", lambda history, target: True)
    monkeypatch.setattr(refine._Measure, "seed", lambda self, missed: 0)
    # (a sliver of w = 1.9e-3, radius 9.5e-4 < tol, holds ~1e-3 of the box: ~8 misses in
    # every batch of 8,192, so even a one-batch estimate shows it, but for 1 in 2,500)
    H, F, G, W, S, lo, hi = _problem(1.9e-3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.9999,
                          time_limit=1.0)
    st = part.stats
    assert part.n_regions == 2 and st["coverage_met"] is False
    # (the estimate is the last confirmation's, or the search's window when the limit cut
    # the next confirmation short before it measured anything)
    assert st["refine_confirmations"] >= 1
    assert st["coverage_estimate"] < 0.9999  # the sliver's share shows
    assert st["coverage_lower"] < st["coverage_estimate"]
    assert any("coverage target 99.99 % was not met" in str(w.message) for w in caught)


def test_a_met_target_is_confirmed_on_a_fresh_sample():
    H, F, G, W, S, lo, hi = _problem()
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    st = part.stats
    assert st["coverage_met"] and st["coverage_confirmed"]
    assert st["coverage_estimate_samples"] >= 10_000
    assert st["coverage_lower"] >= 0.999


def test_the_step_from_a_seeded_sliver_finds_its_neighbour(monkeypatch):
    # z*(θ) = max(0, θ, 2θ - w, 3θ - 3w): two slivers side by side, [0, w] (row 1 active) and
    # [w, 2w] (row 2), both of radius w/2 = 5e-4 < tol, so the walk drops both. The
    # measurement is made to report only the first missed active set it ever sees: the other
    # sliver can then come only from the step across the first one's facet, at the local
    # tolerance 1e-4, which its radius passes.
    import dipctl.mpqp.refine as refine

    w = W_SLIVER
    H = np.array([[1.0]])
    F = np.zeros((1, 1))
    G = -np.ones((3, 1))
    W = np.array([0.0, w, 3.0 * w])
    S = np.array([[-1.0], [-2.0], [-3.0]])
    lo, hi = np.array([-1.0]), np.array([1.0])
    real, first = refine._Measure.measure, []

    def one_mask_only(self, th):
        feasible, missed = real(self, th)
        if missed and not first:
            first.append(next(iter(missed)))
        return feasible, {mk: xs for mk, xs in missed.items() if mk in first}

    monkeypatch.setattr(refine._Measure, "measure", one_mask_only)
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.9999,
                      time_limit=5.0)
    assert part.n_regions == 4 and part.stats["coverage_met"]
    assert part.stats["refine_neighbours_added"] == 1
    for th in (0.5 * w, 1.5 * w):  # the hand law on both slivers
        z = max(0.0, th, 2 * th - w, 3 * th - 3 * w)
        assert _z(part, th) == pytest.approx(z, abs=1e-12)
    # To 99.9 % there is no step (refine._STEP_ABOVE): the sliver not reported (0.05 % of
    # the box) stays missing, and the target is met without it.
    first.clear()
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999,
                      time_limit=5.0)
    assert part.n_regions == 3 and part.stats["coverage_met"]
    assert part.stats["refine_neighbours_added"] == 0
    assert np.isnan([_z(part, 0.5 * w), _z(part, 1.5 * w)]).sum() == 1


def test_two_slivers_seeded_together_are_each_added_once():
    # Both slivers of the problem above are sampled in the first batch, and each lies across
    # a facet of the other: the step must not add the one already seeded a second time.
    w = W_SLIVER
    H, F, G = np.array([[1.0]]), np.zeros((1, 1)), -np.ones((3, 1))
    W, S = np.array([0.0, w, 3.0 * w]), np.array([[-1.0], [-2.0], [-3.0]])
    part = solve_mpqp(H, F, G, W, S, np.array([-1.0]), np.array([1.0]), tol=1e-3, workers=1,
                      coverage=0.999)
    assert part.n_regions == 4 and part.stats["coverage_met"]
    assert len({row.tobytes() for row in part.active}) == part.n_regions


def test_a_feasible_set_of_no_volume_stops_the_search(monkeypatch):
    # Every sample measured infeasible (as on a feasible set of no volume): with no time limit
    # the search must still end, saying the target was not met, instead of drawing forever.
    import dipctl.mpqp.refine as refine

    monkeypatch.setattr(refine._Measure, "measure", lambda self, th: (
        setattr(self, "drawn", self.drawn + len(th)), (0, {}))[1])
    H, F, G, W, S, lo, hi = _problem()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    assert part.stats["coverage_met"] is False
    assert part.stats["refine_samples"] == refine._EMPTY_DRAWS
    assert any("stopped: stalled" in str(w.message) for w in caught)


def test_the_time_limit_stops_a_batch_midway(monkeypatch):
    # A batch made slow on purpose (every sample gets a QP of 1 ms: ~8 s a batch) must not
    # hold the time limit up: the refinement stops within about a second of it, mid-batch.
    import time

    import dipctl.mpqp.refine as refine

    real = refine._step_active_masks

    def slow(points):
        time.sleep(1e-3 * len(points))
        return real(points)

    monkeypatch.setattr(refine, "_step_active_masks", slow)
    monkeypatch.setattr(refine, "_indexed", lambda index, th, eps: np.full(len(th), -1))
    H, F, G, W, S, lo, hi = _problem()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.9999,
                          time_limit=0.5)
    assert time.perf_counter() - t0 < 2.0
    assert part.stats["coverage_met"] is False and part.n_regions == 2


def test_the_index_changes_no_answer_and_saves_the_qps(monkeypatch):
    # The same build with the index switched off (every sample that passes the outer bound
    # gets its QP): the same regions, the same samples and estimate, and far fewer QPs with it.
    from dipctl.mpqp import refine

    H, F, G, W, S, lo, hi = _problem()
    got = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-2, workers=1, coverage=0.9999)
    monkeypatch.setattr(refine, "_indexed", lambda index, th, eps: np.full(len(th), -1))
    want = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-2, workers=1, coverage=0.9999)
    for name in ("A", "b", "offsets", "law_F", "law_g"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    for key in ("refine_samples", "coverage_estimate", "coverage_met", "refine_added"):
        assert got.stats[key] == want.stats[key]
    assert got.stats["refine_samples"] >= 3 * refine._BATCH
    assert got.stats["refine_qp_samples"] < 0.01 * want.stats["refine_qp_samples"]


def test_the_index_is_remade_when_the_regions_added_since_hold_many_samples(monkeypatch):
    # θ in [-1, 1], z ≥ θ, z ≥ 2θ - 1/2: regions θ ≤ 0 (radius 0.5), 0 ≤ θ ≤ 1/2 and θ ≥ 1/2
    # (radius 0.25 each). The walk at tol 0.3 keeps the first only; the refinement adds the
    # other two, which hold half the samples: the index is remade, and their samples need no
    # more QPs. Never remade (_STALE above 1), every one of them gets its QP.
    from dipctl.mpqp import refine

    made = []
    real = refine._index
    monkeypatch.setattr(refine, "_index", lambda fin, *a, **k: made.append(len(fin.r)) or
                        real(fin, *a, **k))
    H, F, G, W, S, lo, hi = _problem(0.5)
    got = solve_mpqp(H, F, G, W, S, lo, hi, tol=0.3, workers=1, coverage=0.999)
    assert made[0] == 1 and made[-1] == 3 and len(made) == 2
    monkeypatch.setattr(refine, "_STALE", 2.0)
    made.clear()
    stale = solve_mpqp(H, F, G, W, S, lo, hi, tol=0.3, workers=1, coverage=0.999)
    assert made == [1]
    np.testing.assert_array_equal(got.A, stale.A)
    assert got.n_regions == 3 and got.stats["coverage_met"]
    assert got.stats["refine_samples"] == stale.stats["refine_samples"]
    assert stale.stats["refine_qp_samples"] > 0.4 * stale.stats["refine_samples"]
    assert got.stats["refine_qp_samples"] < 0.5 * stale.stats["refine_qp_samples"]


def test_the_samples_qps_in_the_workers_build_the_same_partition(monkeypatch):
    # The index switched off, so that every sample that passes the outer bound gets its QP,
    # in the two workers or in this process: the same regions and the same counts.
    from dipctl.mpqp import refine

    monkeypatch.setattr(refine, "_indexed", lambda index, th, eps: np.full(len(th), -1))
    H, F, G, W, S, lo, hi = _problem(1.9e-3)
    got = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=2, coverage=0.999)
    want = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1, coverage=0.999)
    assert got.stats["workers"] == 2 and want.stats["workers"] == 1
    assert got.stats["refine_confirmations"] >= 1
    for name in ("A", "b", "offsets", "law_F", "law_g"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    for key in ("refine_samples", "refine_qp_samples", "qps", "coverage_estimate"):
        assert got.stats[key] == want.stats[key]


@pytest.mark.parametrize("planes", ["ball", "few"])
def test_the_screened_outer_bound_rejects_only_what_the_bound_rejects(planes):
    # "ball": random supporting rows of a ball, many nearly redundant, too many for a few to
    # stand for: every row is tested too, and the answers are the full product's. "few": six
    # planes each cut 150 times to rounding (as the walk's border facets: one plane, many
    # regions): a few rows stand for all. Either way no sample that meets every row may be
    # rejected (that would lose a feasible sample), and of those the bound rejects few may
    # pass (each costs a QP); no rows at all reject nothing.
    from dipctl.mpqp.refine import _OUTER_EPS, _SCREEN_MAX, _Screened

    rng = np.random.default_rng(8)
    n = 5
    if planes == "ball":
        B = rng.standard_normal((900, n))
        b = rng.uniform(0.6, 0.9, len(B))
    else:
        B = np.repeat(rng.standard_normal((6, n)), 150, axis=0)
        B += 1e-3 * rng.standard_normal(B.shape)
        b = np.repeat(rng.uniform(0.3, 0.5, 6), 150) + rng.uniform(0.0, 1e-3, len(B))
    B /= np.linalg.norm(B, axis=1, keepdims=True)
    screened = _Screened(B, b, n)
    assert 0 < screened.b.size <= _SCREEN_MAX
    assert (screened.rest is None) == (planes == "few")
    th = rng.uniform(-1.0, 1.0, size=(200000, n))
    want = np.all(th @ B.T <= b + _OUTER_EPS, axis=1)
    got = screened.holds(th)
    assert 0.001 < want.mean() < 0.5
    assert got[want].all()
    if planes == "ball":
        np.testing.assert_array_equal(got, want)
    else:
        assert 0 < (got & ~want).sum() < 0.01 * want.sum()
    # (one row: two samples on either side of its threshold, b + _OUTER_EPS)
    x = B[0] * (b[0] + 0.5 * _OUTER_EPS)
    y = B[0] * (b[0] + 2.0 * _OUTER_EPS)
    assert _Screened(B[:1], b[:1], n).holds(np.array([x, y])).tolist() == [True, False]
    empty = _Screened(np.zeros((0, n)), np.zeros(0), n)
    assert empty.holds(th).all()
