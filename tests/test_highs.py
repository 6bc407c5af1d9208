"""The region engine's accurate LP re-solve through highspy (HiGHS's public Python API)."""

from __future__ import annotations

import numpy as np

from dipctl import mpqp


def test_chebyshev_ball_of_a_box_and_a_cut():
    # max ρ s.t. the ball of radius ρ about θ̃ stays in [-1, 1]² and below θ̃1 <= 0.5
    R, r = np.array([[1.0, 0.0]]), np.array([0.5])
    y = mpqp._highs_max_last(*mpqp._ball_lp(R, r, 2))
    assert y is not None
    np.testing.assert_allclose(y[2], 0.75, atol=1e-9)  # (0.5 - (-1)) / 2
    np.testing.assert_allclose(y[0], -0.25, atol=1e-9)


def test_no_optimum_is_none():
    # unbounded: max y s.t. -y <= 0
    assert mpqp._highs_max_last(np.array([[-1.0]]), np.array([0.0])) is None


def test_no_private_solver_modules():
    import pathlib
    import re

    pattern = re.compile(r"import .*\._|from [a-z]+(\.[a-z]+)*\._")
    # every module of dipctl, the engine's package included (dipctl/mpqp/__init__.py's parents)
    hits = [f"{p.name}:{i}" for p in pathlib.Path(mpqp.__file__).parents[1].rglob("*.py")
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
            if pattern.search(line)]
    assert hits == []


def test_chebyshev_radius_falls_back_to_highs_when_daqp_does_not_finish(monkeypatch):
    # ~1 % of the Chebyshev LPs of both-constraints-case1 end with daqp's flag != 1; the
    # radius then comes from HiGHS, and is -inf (undecided: never kept) if HiGHS fails too.
    from dipctl.mpqp import lp

    R, r = np.array([[1.0, 0.0]]), np.array([0.5])
    monkeypatch.setattr(lp.daqp, "solve", lambda *a, **k: (np.zeros(3), 0.0, -1, {}))
    x, rad = lp._region_radius(R, r, 2, lp._Counter())
    np.testing.assert_allclose(rad, 0.75, atol=1e-9)
    np.testing.assert_allclose(x[0], -0.25, atol=1e-9)  # (x[1] is any of [-0.25, 0.25])
    monkeypatch.setattr(lp, "_highs_max_last", lambda Ar, br: None)
    assert lp._region_radius(R, r, 2, lp._Counter())[1] == -np.inf
