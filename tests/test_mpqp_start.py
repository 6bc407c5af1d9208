"""The active set at a parameter (dipctl.mpqp.start): daqp's workspace, kept per problem and
thread, answers as a solve from scratch does, whatever was solved before and in whichever
thread."""

import threading

import daqp
import numpy as np

import dipctl
from dipctl.mpqp.lp import _lp_bounds
from dipctl.mpqp.normalise import _normalise
from dipctl.mpqp.start import _qp_active_set
from dipctl.mpqp.walk import _Counter
from dipctl.scenario import parse_scenario


def _problem(cart_steps):
    mpc = f"{{cart_bounds: [-0.5, 0.5], cart_bound_steps: {cart_steps}}}"
    sc = parse_scenario(f"name: s\nmpc: {mpc}\n")
    p = dipctl.mpc_problem(sc)
    return _normalise(p.H, p.F, p.G, p.W, p.S, p.c, p.lower, p.upper)


def _from_scratch(nrm, th):
    m, nz = nrm.M.shape
    low, sense = _lp_bounds(m)
    _, _, flag, info = daqp.solve(np.eye(nz), np.zeros(nz), nrm.M, nrm.d + nrm.E @ th, low,
                                  sense.copy(), primal_tol=1e-12)
    return None if flag != 1 else np.flatnonzero(info["lam"] > 0).tolist()


def test_the_workspace_answers_as_a_solve_from_scratch_in_any_order_and_thread():
    a, b = _problem("null"), _problem(20)  # (every step: 306 rows; 20 steps)
    X = np.random.default_rng(3).uniform(-1.0, 1.0, (600, a.E.shape[1]))
    ref_a = [_from_scratch(a, x) for x in X]
    ref_b = [_from_scratch(b, x) for x in X]
    assert 50 < sum(r is None for r in ref_a) < 550  # (feasible and infeasible ones, both)
    assert len({tuple(r) for r in ref_a if r is not None}) > 20
    c = _Counter()
    # Interleaved problems (a new workspace each switch) and the samples in reverse order: the
    # working set a solve ends with must not leak into the next.
    got_a, got_b = [], []
    for x in X[::-1]:
        got_a.append(_qp_active_set(a, x, c))
        got_b.append(_qp_active_set(b, x, c))
    assert got_a[::-1] == ref_a and got_b[::-1] == ref_b
    out = {}

    def run(name, nrm):
        out[name] = [_qp_active_set(nrm, x, _Counter()) for x in X for _ in range(2)][::2]

    threads = [threading.Thread(target=run, args=(k, nrm)) for k, nrm in (("a", a), ("b", b))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert out["a"] == ref_a and out["b"] == ref_b


def test_the_masks_of_a_batch_are_the_active_sets_of_one_solve_each():
    # The refinement's batched form: bit i of each mask is row i of the active set, None
    # where the QP is infeasible; the same answers as one solve each, in reverse order.
    from dipctl.mpqp.start import _qp_active_masks

    nrm = _problem("null")
    X = np.random.default_rng(4).uniform(-1.0, 1.0, (400, nrm.E.shape[1]))
    want = [_from_scratch(nrm, x) for x in X]
    assert 20 < sum(r is None for r in want) < 380
    assert any(r is not None and max(r, default=0) > 64 for r in want)  # (past one word)
    got = _qp_active_masks(nrm, X[::-1])[::-1]
    assert got == [None if r is None else sum(1 << i for i in r) for r in want]
