r"""Multi-parametric quadratic programming: the explicit solution as a polyhedral partition.

The problem is

.. math::

    z^*(\theta) = \arg\min_z \tfrac12 z^T H z + (F\theta + c)^T z
    \quad \text{s.t.} \quad G z \le W + S\theta, \qquad \theta \in [\text{lower}, \text{upper}],

with :math:`H \succ 0`. Its solution is continuous and piecewise affine over a partition of the
feasible parameters into polyhedral *critical regions*, one per optimal active set.

Algorithm (our own implementation; the normalised form after Arnström and Axehill, 2024)
------------------------------------------------------------------------------------------
1. **Normalise.** With :math:`H = LL^T` and :math:`v = L^Tz + L^{-1}(F\theta + c)` the problem
   becomes the least-distance problem :math:`\min \tfrac12\|v\|^2` s.t. :math:`Mv \le d + E\theta`
   (:math:`M = GL^{-T}`, :math:`d = W + GH^{-1}c`, :math:`E = S + GH^{-1}F`). The rows of
   :math:`M` are scaled to unit norm and θ is scaled to the box [-1, 1]
   (:math:`\tilde\theta = (\theta - \text{centre}) / \text{halfwidth}`). All geometry below is in
   these coordinates, where the study's problem (cond(H) ≈ 5e9) is well conditioned. Rows of
   :math:`M` that vanish are parameter-only constraints (kept in every region); duplicated rows
   are dropped (their copies are reported active whenever the kept row is).
2. **Drop rows that are never active.** One LP per row in (θ, v) space decides whether the
   row can be tight anywhere in the box together with all the others; a row that cannot is
   slack at every feasible point (the feasible set is convex) and is removed before anything
   else (2 of the 306 rows of the full both-constraints problem).
3. **Start.** One QP (daqp) at the box centre gives the first active set; if the centre is
   infeasible, the Chebyshev centre of the feasible set in (θ, v) space is used. If no parameter
   in the box is feasible, the result has 0 regions (no error is raised).
4. **Walk the partition by adjacency**, in rounds. A candidate active set A is evaluated once
   (a bit mask in a visited map): LICQ (the Cholesky factor of :math:`M_AM_A^T` has no diagonal
   below ``_LICQ_TOL``), then the multipliers
   :math:`\lambda_A(\tilde\theta) = -(M_AM_A^T)^{-1}(d_A + E_A\tilde\theta) \ge 0` and the
   inactive slacks define the region, and ONE always-feasible LP gives its Chebyshev radius ρ
   (negative when the region is empty: then -ρ is the least uniform relaxation that makes it
   non-empty). ρ ≥ tol: the region is **kept**; -1e-5 ≤ ρ < tol: **thin** (a sliver or a
   lower-dimensional face; dropped and never explored from); below: empty. (Most candidates
   of the constrained problems are slivers; a first small LP over the rows tightest at a point
   of the candidate's closure, whose radius bounds the true one from above, decided too few of
   them to pay for itself and was dropped: see docs/benchmarks.md.) Rows whose multiplier or
   slack vanishes identically are decided by a lexicographic perturbation, so that exactly one
   of several coinciding regions is kept; the active sets one degenerate pivot away from a
   rejected one are candidates too (at a degenerate vertex the QP may answer only a basis the
   rule rejects, and the one it keeps need not be a facet away from any region).
   A kept region is cleaned up at once (redundant rows removed, see 6), and across each facet
   its neighbour is named without a solve: on λ_i = 0 the set A minus {i}; on slack_j = 0 the
   set A ∪ {j}, or when that fails LICQ a swap (A ∪ {j}) minus {k} with α_k > 0 (the ratio test
   of the multiplier segment; no such k: the facet bounds the feasible set). Those are the next
   round's candidates, so the work follows the number of regions and their facets, not the
   number of active-set combinations. A facet whose named neighbour is thin is crossed by a QP
   at 4·tol beyond it (stepping over the sliver: on the full both-constraints problem this
   found 58 of its 1681 regions with engine version 2); a facet whose named neighbours are all
   empty or fail LICQ (a degenerate facet) by QPs at min(tol, ρ/2) and 4·tol beyond it. The
   points come free from the facet certificates (6). Every evaluation is an independent task:
   large rounds run in forked worker processes (``workers``), and the result does not depend
   on their number.
   **Symmetry.** When the data are exactly symmetric (c = 0, lower = -upper, and the rows of
   (G, W, S) a permutation of those of (-G, W, -S): every symmetric-bound MPC about an
   equilibrium), z*(-θ) = -z*(θ), and the region of the mirrored active set is the mirror
   image of the region, with law (F, -g). Only one candidate of each mirror pair is evaluated;
   the other is decided as its image, exactly (negation is exact in floating point), in the
   walk, the cover pass and the refinement alike (:mod:`dipctl.mpqp.symmetry`). On
   both-constraints-case1 the walk then takes 16-19 s instead of 28-44 s, for the same regions.
5. **Repair check.** Sample parameters (fixed seed), solve the QP at those that no region
   contains, and restart the walk from any active set not seen yet (``stats["repairs"]``).
   **Coverage target** (``coverage``, optional): seeded batches of uniform parameters measure
   the share of the feasible ones that the regions hold (one QP each), and each feasible one in
   no region gets the region of its optimal active set, kept however thin (as for ``cover``),
   until the share measured before seeding meets the target or a limit stops it
   (:mod:`dipctl.mpqp.refine`). The walk's regions are untouched: it only adds slivers. A
   sample is first looked up in an index of the regions (the regions that hold most of a
   fixed sample first, each region's most discriminating rows first), which places nearly
   every sample with no QP; the others get their QP, which names their active set, whose
   region is tested next (compiled from 1,000 regions on: :mod:`dipctl.mpqp.held`).
6. **Clean-up** of each kept region: rows that hold on the whole box are dropped without an LP;
   rays from the Chebyshev centre certify some facets (and give a point on each, and a way out
   through it); the bounding box (at most 2·nθ LPs: none for a box face a ray hit first) is
   kept for the point-location tree, decides the box's own faces, and drops every row that
   holds on all of it; daqp's ``minrep`` (in C) names the rows whose plane meets the region,
   which are kept with no LP; each row it calls redundant is proved so by one nearly parallel
   row and the bounding box (a weak-duality bound, no LP) or by one LP over the rows minrep
   kept (a superset of the region: its maximum bounds the true one; one warm-started daqp
   workspace for all of a region's rows, and HiGHS where daqp's maximum is within its known
   shortfall of the threshold), and kept otherwise, so a facet is never dropped whatever
   minrep answers. Every facet's way out is checked against the kept rows (for the regions
   whose facets are crossed). On both-constraints-case1 this takes ~45 LPs a region (274
   before these steps); the regions keep ~134 facets each, two thirds of which shave less
   than 1e-7 off the region (measured by HiGHS, row by row). The law
   z(θ) is computed in the original coordinates by a null-space KKT solve with iterative
   refinement in extended precision.

LPs are solved by daqp (a dual active-set solver in C, here in its proximal-point LP mode): a
call costs ~12-50 µs against ~4 ms for scipy's ``linprog(method="highs")`` (~1 ms through HiGHS's
low-level interface). Every LP is feasible and bounded by construction, because daqp's
infeasibility detection proved unreliable on the thin slabs (many nearly parallel rows) of the
study's problem, and daqp's LP optimum is only a lower bound (its point is feasible, but it can
stop ~2e-6 short on such slabs): radii within 3e-6 below tol are re-solved accurately (daqp
with a tight proximal stopping rule, then HiGHS with 1e-10 tolerances). QPs are solved by daqp.
BLAS is limited to one thread while building (threadpoolctl): on small matrices multi-threaded
BLAS is much slower.

Tolerance
---------
One number, ``tol``, in the scaled box (θ̃ in [-1, 1]): a region is kept when its Chebyshev radius
in θ̃ is at least ``tol``. It decides which regions are kept, not which points are accepted: a
point θ is inside region i when ``min(b_i - A_i θ) ≥ -1e-9`` (:data:`dipctl.regions.LOCATE_EPS`;
the stored rows are scaled so that the slack is the θ̃-distance to the facet). A point in a
dropped sliver lies in no region: the caller's fallback (the online QP) answers there.

Modules
-------
One per stage (``dipctl/mpqp/``); the numbers are the steps above.

- ``solve.py``: the entry point :func:`solve_mpqp` (input checks, then the stages in order).
- ``partition.py``: the result :class:`Partition`, :class:`BuildLimitError`,
  :class:`AccuracyWarning`, ``ENGINE_VERSION``.
- ``normalise.py``: 1, the least-distance form in the scaled box.
- ``prune.py``: 2, the rows that are never active.
- ``start.py``: 3, the optimal active set at a parameter (a QP), and the first one.
- ``licq.py``: LICQ of an active set (the factor of M_A M_Aᵀ).
- ``critical_region.py``: an active set's region rows and the lexicographic rule.
- ``kernels.py``: the compiled (numba) per-candidate arithmetic of ``licq.py`` and
  ``critical_region.py``, bit for bit the numpy formulation's, and the point tests of
  ``held.py``.
- ``candidate.py``: 4, one candidate decided (kept, thin, empty, ...) and its neighbours.
- ``walk.py``: 4, the adjacency walk and the tasks the workers run (``_TASK``).
- ``pool.py``: the forked worker processes.
- ``repair.py``: 5, the repair check; ``cover.py``: the ``cover`` points; ``refine.py``: the
  coverage target; ``held.py``: its point tests (which region holds a sample).
- ``cleanup.py``: 6, redundant rows, facet certificates and exits, the bounding box.
- ``law.py``: 6, the affine law z(θ) of an active set.
- ``finalise.py``: the kept regions assembled into a :class:`Partition`'s arrays.
- ``check.py``: the partition's check of itself (:func:`check_partition`).
- ``lp.py``: the LP back-ends (daqp, HiGHS) and the Chebyshev-ball LP.
- ``tolerances.py``: the numerical thresholds, with the reasons for their values.
"""

# What other modules and the tests import from here, as before the split into modules: the
# names not in __all__ re-exported explicitly (``X as X``). ``_TASK`` is the walk's one dict, not
# a copy (it is filled and cleared in place).
from dipctl.mpqp.candidate import _candidate as _candidate
from dipctl.mpqp.check import CHECK_CENTRES as CHECK_CENTRES
from dipctl.mpqp.check import CHECK_RTOL as CHECK_RTOL
from dipctl.mpqp.check import COVERAGE_WARN as COVERAGE_WARN
from dipctl.mpqp.check import check_partition as check_partition
from dipctl.mpqp.lp import _ball_lp as _ball_lp
from dipctl.mpqp.lp import _highs_max_last as _highs_max_last
from dipctl.mpqp.partition import ENGINE_VERSION as ENGINE_VERSION
from dipctl.mpqp.partition import AccuracyWarning as AccuracyWarning
from dipctl.mpqp.partition import BuildLimitError, Partition
from dipctl.mpqp.pool import _Pool as _Pool
from dipctl.mpqp.solve import solve_mpqp
from dipctl.mpqp.walk import _TASK as _TASK

__all__ = ["BuildLimitError", "Partition", "solve_mpqp"]
