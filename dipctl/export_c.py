"""Export an explicit law as self-contained C99: a header, a source file and a test program.

The generated code has no dependencies (not even libm), allocates nothing and keeps all data in
``static const`` arrays. It answers exactly like :meth:`dipctl.mpqp.Partition.locate` /
``evaluate`` (same rows, same tolerance, the lowest region index on shared facets; a NaN state is
outside every region):

- the rule of :func:`dipctl.regions.choose_region`: the lowest region that really contains the
  state (every slack ``b_k - A_k x >= -1e-12``; rows are tested in order and a region is
  abandoned at its first violated row); if none does, the region with the largest smallest
  slack, provided it is at least ``-tol`` (a state in the tolerance band beyond a facet);
- small partitions are searched sequentially in index order (for the study's 17-19 regions this
  is faster than any tree: a few dozen multiply-adds before the first hit on average);
- large partitions (more than ``tree_min_regions``) first walk a k-d tree over the regions'
  bounding boxes (padded like :meth:`Partition.search_tree`) to one leaf, then search that
  leaf's candidate regions in ascending order.

Generated files (``<prefix>`` from the scenario name, e.g. ``dipctl_paper_case1``):

``<prefix>.h``
    Provenance comment (scenario, cache key, dipctl version, region count, box, tolerance,
    precision), sizes, and ``<prefix>_locate``, ``<prefix>_u0``, ``<prefix>_z``.
``<prefix>.c``
    The data and the search.
``<prefix>_test.c``
    ``main``: reads states (``ntheta`` numbers per line) from stdin and prints
    ``region u0`` per line (``%.17g``); with the argument ``bench [repeats]`` it times the
    evaluation over the states read and prints nanoseconds per call.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from dipctl.regions import SearchTree

__all__ = ["export_c"]

#: Use the k-d tree above this many regions (below, a sequential search is faster).
TREE_MIN_REGIONS = 64
#: Slack above -_TIE counts as really inside (dipctl.regions.choose_region).
_TIE = 1e-12


def _ident(name: str) -> str:
    s = re.sub(r"[^0-9A-Za-z_]", "_", name).strip("_").lower() or "law"
    return "dipctl_" + s if not s.startswith("dipctl") else s


def _literal(v: float, precision: str) -> str:
    """One number as a C literal (``repr`` round-trips doubles exactly)."""
    t = repr(float(v))
    if "e" not in t and "." not in t and "n" not in t:
        t += ".0"
    return t + ("f" if precision == "float" else "")


def _fmt(values, precision: str, per_line: int = 6) -> str:
    """A 1-D array as the body of a C initialiser, ``per_line`` numbers to a line."""
    flat = np.asarray(values, dtype=float).ravel()
    out = [
        "    " + ", ".join(_literal(v, precision) for v in flat[s : s + per_line]) + ","
        for s in range(0, len(flat), per_line)
    ]
    return "\n".join(out) if out else "    0"


def _fmt_rows(values, precision: str) -> str:
    """A 2-D or 3-D array as a braced C initialiser body (one innermost row per line)."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return "    {0}"
    if arr.ndim == 2:
        return "\n".join("    {" + ", ".join(_literal(v, precision) for v in row) + "},"
                         for row in arr)
    return "\n".join(
        "    {" + ", ".join("{" + ", ".join(_literal(v, precision) for v in row) + "}"
                           for row in mat) + "},"
        for mat in arr
    )


def _fmt_int(values, per_line: int = 16) -> str:
    flat = np.asarray(values, dtype=np.int64).ravel()
    out = [
        "    " + ", ".join(str(int(v)) for v in flat[s : s + per_line]) + ","
        for s in range(0, len(flat), per_line)
    ]
    return "\n".join(out) if out else "    0"


def _dot_expr(ntheta: int, row: str, x: str = "x") -> str:
    return " + ".join(f"{row}[{j}] * {x}[{j}]" for j in range(ntheta))


def export_c(partition, out_dir, *, scenario_name: str, key: str = "", precision: str = "double",
             full_z: bool = True, tree_min_regions: int = TREE_MIN_REGIONS, version=None,
             box_labels=None) -> list[Path]:
    """Write the explicit law of ``partition`` as C99 files in ``out_dir``.

    Parameters
    ----------
    partition : Partition
    out_dir : path
        Created if missing.
    scenario_name : str
        Goes into the provenance and the file/function prefix (``dipctl_<name>``).
    key : str
        The partition's cache key (provenance).
    precision : {"double", "float"}
        The C type of the data and the arithmetic.
    full_z : bool
        Also export every entry of the law (``<prefix>_z``), not only u0.
    tree_min_regions : int
        Use the k-d tree from this many regions on.
    version : str, optional
        dipctl version for the provenance (default ``dipctl.__version__``).
    box_labels : sequence of str, optional
        Names of the parameters, for the provenance comment.

    Returns
    -------
    list of Path
        The header, the source and the test program.
    """
    if precision not in ("double", "float"):
        raise ValueError(f"precision must be 'double' or 'float', got {precision!r}")
    if version is None:
        from dipctl import __version__ as version
    p = partition
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = _ident(scenario_name)
    guard = prefix.upper() + "_H"
    P = prefix.upper()
    nth, nz, nreg = int(p.ntheta), int(p.nz), int(p.n_regions)
    nrows = int(p.A.shape[0])
    use_tree = nreg >= tree_min_regions
    real = precision
    labels = list(box_labels) if box_labels is not None else [f"x{j}" for j in range(nth)]
    box = ", ".join(f"{lab} [{lo:.6g}, {hi:.6g}]"
                    for lab, lo, hi in zip(labels, p.lower, p.upper, strict=True))

    # ---------------------------------------------------------------- header
    h = f"""/*
 * Explicit MPC law exported by dipctl {version}.
 *
 *   scenario   : {scenario_name}
 *   cache key  : {key or "(none)"}
 *   regions    : {nreg}  ({nrows} inequality rows, {nz} decision variables, {nth} parameters)
 *   box        : {box}
 *   tolerance  : {p.tol:.3g} (rows are scaled so that the slack b - A x is the distance in the
 *                box scaled to [-1, 1]; a state is in the lowest region with every slack
 *                >= -1e-12, else in the region with the largest smallest slack if that is
 *                >= -tolerance, else in none)
 *   search     : {"k-d tree over region bounding boxes, then the leaf's regions in order"
                   if use_tree else "sequential, in region order (lowest index on shared facets)"}
 *   precision  : {precision}
 *
 * Self-contained C99: no allocation, no library calls. Not generated for editing.
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define {P}_NTHETA {nth}
#define {P}_NZ {nz}
#define {P}_N_REGIONS {nreg}

typedef {real} {prefix}_real;

/* Region containing x (lowest index on shared facets), or -1 outside every region. */
int {prefix}_locate(const {prefix}_real x[{P}_NTHETA]);

/* First move u0(x): writes *u0 and returns the region, or returns -1 (u0 untouched). */
int {prefix}_u0(const {prefix}_real x[{P}_NTHETA], {prefix}_real *u0);
"""
    if full_z:
        h += f"""
/* The whole optimiser z*(x): writes z and returns the region, or returns -1 (z untouched). */
int {prefix}_z(const {prefix}_real x[{P}_NTHETA], {prefix}_real z[{P}_NZ]);
"""
    h += """
#ifdef __cplusplus
}
#endif

#endif
"""
    # ---------------------------------------------------------------- source
    # Within a region the order of its rows does not change the answer, only how soon a
    # region that does not contain x is rejected: put the rows most often violated first
    # (estimated at random states in the box; sequential search only).
    order = np.arange(nrows)
    if not use_tree and nrows:
        rng = np.random.default_rng(0)
        Xs = rng.uniform(p.lower, p.upper, (2000, nth))
        hits = (Xs @ p.A.T > p.b).sum(axis=0)
        order = np.concatenate([
            p.offsets[r] + np.argsort(-hits[p.offsets[r] : p.offsets[r + 1]], kind="stable")
            for r in range(nreg)
        ])
    A_rows = p.A[order]
    b_rows = p.b[order]
    F0 = p.law_F[:, 0, :]
    g0 = p.law_g[:, 0]
    c = [f"""/* {prefix}.c: see {prefix}.h for the provenance. Generated by dipctl {version}. */
#include "{prefix}.h"

typedef {prefix}_real real;

#define TIE {_literal(_TIE, precision)}
#define TOL {_literal(p.tol, precision)}

/* Inequality rows: region r owns rows OFFSETS[r] .. OFFSETS[r+1]-1; slack B[k] - A[k] x. */
static const real A[{max(nrows, 1)}][{nth}] = {{
{_fmt_rows(A_rows, precision)}
}};
static const real B[{max(nrows, 1)}] = {{
{_fmt(b_rows, precision)}
}};
static const int OFFSETS[{nreg + 1}] = {{
{_fmt_int(p.offsets)}
}};
/* u0 law of each region: u0 = F0[r] x + G0[r]. */
static const real F0[{max(nreg, 1)}][{nth}] = {{
{_fmt_rows(F0, precision)}
}};
static const real G0[{max(nreg, 1)}] = {{
{_fmt(g0, precision)}
}};
"""]
    if full_z:
        c.append(f"""/* Whole law: z = FZ[r] x + GZ[r]. */
static const real FZ[{max(nreg, 1)}][{nz}][{nth}] = {{
{_fmt_rows(p.law_F, precision)}
}};
static const real GZ[{max(nreg, 1)}][{nz}] = {{
{_fmt_rows(p.law_g, precision)}
}};
""")
    c.append(f"""
/* Every slack of region r is >= -TIE at x (a NaN state fails every row). */
static int contains(int r, const real *x)
{{
    int k;
    for (k = OFFSETS[r]; k < OFFSETS[r + 1]; ++k) {{
        const real *a = A[k];
        if (!(B[k] - ({_dot_expr(nth, "a")}) >= -TIE))
            return 0;
    }}
    return 1;
}}

/* The smallest slack of region r at x. */
static real worst_slack(int r, const real *x)
{{
    int k;
    real w = 0, s;
    for (k = OFFSETS[r]; k < OFFSETS[r + 1]; ++k) {{
        const real *a = A[k];
        s = B[k] - ({_dot_expr(nth, "a")});
        if (k == OFFSETS[r] || s < w || s != s)
            w = s;
    }}
    return w;
}}
""")
    if use_tree:
        hw = 0.5 * (p.upper - p.lower)
        pad = 2.0 * p.tol * hw
        tree = SearchTree.build(p.bbox[:, 0] - pad, p.bbox[:, 1] + pad, p.lower, p.upper)
        n_nodes = len(tree.split_dim)
        c.append(f"""
/* k-d tree: internal node i goes LEFT when x[DIM[i]] <= VAL[i]; leaves have DIM = -1 and list
   regions ITEMS[START[i] .. STOP[i]-1], ascending. */
static const int DIM[{n_nodes}] = {{
{_fmt_int(tree.split_dim)}
}};
static const real VAL[{n_nodes}] = {{
{_fmt(tree.split_val, precision)}
}};
static const int LEFT[{n_nodes}] = {{
{_fmt_int(tree.left)}
}};
static const int RIGHT[{n_nodes}] = {{
{_fmt_int(tree.right)}
}};
static const int START[{n_nodes}] = {{
{_fmt_int(tree.leaf_start)}
}};
static const int STOP[{n_nodes}] = {{
{_fmt_int(tree.leaf_stop)}
}};
static const int ITEMS[{max(len(tree.items), 1)}] = {{
{_fmt_int(tree.items)}
}};

int {prefix}_locate(const real x[{P}_NTHETA])
{{
    int node = 0, k;
    while (DIM[node] >= 0)
        node = (x[DIM[node]] <= VAL[node]) ? LEFT[node] : RIGHT[node];
    for (k = START[node]; k < STOP[node]; ++k)
        if (contains(ITEMS[k], x))
            return ITEMS[k];
    {{  /* No region really contains x: the nearest within TOL (rare). */
        int best = -1;
        real best_w = -TOL;
        for (k = START[node]; k < STOP[node]; ++k) {{
            real w = worst_slack(ITEMS[k], x);
            if (w > best_w || (best < 0 && w >= best_w)) {{
                best = ITEMS[k];
                best_w = w;
            }}
        }}
        return best;
    }}
}}
""")
    else:
        c.append(f"""
int {prefix}_locate(const real x[{P}_NTHETA])
{{
    int r;
    for (r = 0; r < {P}_N_REGIONS; ++r)
        if (contains(r, x))
            return r;
    {{  /* No region really contains x: the nearest within TOL (rare). */
        int best = -1;
        real best_w = -TOL;
        for (r = 0; r < {P}_N_REGIONS; ++r) {{
            real w = worst_slack(r, x);
            if (w > best_w || (best < 0 && w >= best_w)) {{
                best = r;
                best_w = w;
            }}
        }}
        return best;
    }}
}}
""")
    c.append(f"""
int {prefix}_u0(const real x[{P}_NTHETA], real *u0)
{{
    int r = {prefix}_locate(x);
    if (r >= 0) {{
        const real *f = F0[r];
        *u0 = {_dot_expr(nth, "f")} + G0[r];
    }}
    return r;
}}
""")
    if full_z:
        c.append(f"""
int {prefix}_z(const real x[{P}_NTHETA], real z[{P}_NZ])
{{
    int r = {prefix}_locate(x), i;
    if (r >= 0) {{
        for (i = 0; i < {P}_NZ; ++i) {{
            const real *f = FZ[r][i];
            z[i] = {_dot_expr(nth, "f")} + GZ[r][i];
        }}
    }}
    return r;
}}
""")
    src = "".join(c)

    # ---------------------------------------------------------------- test program
    fmt_in = "%lf"
    test = f"""/* {prefix}_test.c: exercise the exported law (generated by dipctl {version}).
 *
 *   {prefix}_test < states.txt          one state per line ({nth} numbers); prints
 *                                       "region u0" per line (u0 = nan outside)
 *   {prefix}_test bench [R] < states    time R passes (default 100) over the states; prints
 *                                       the nanoseconds per evaluation
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "{prefix}.h"

#define MAX_STATES 200000

static {prefix}_real states[MAX_STATES][{P}_NTHETA];

static int read_states(void)
{{
    int n = 0, j;
    double v;
    while (n < MAX_STATES) {{
        for (j = 0; j < {P}_NTHETA; ++j) {{
            if (scanf("{fmt_in}", &v) != 1)
                return n;
            states[n][j] = ({prefix}_real)v;
        }}
        ++n;
    }}
    return n;
}}

int main(int argc, char **argv)
{{
    int n = read_states(), i;
    if (argc > 1 && strcmp(argv[1], "bench") == 0) {{
        long repeats = argc > 2 ? atol(argv[2]) : 100, rep;
        struct timespec t0, t1;
        volatile double sink = 0.0;
        double ns;
        if (n == 0 || repeats < 1)
            return 1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (rep = 0; rep < repeats; ++rep)
            for (i = 0; i < n; ++i) {{
                {prefix}_real u = 0;
                {prefix}_u0(states[i], &u);
                sink += (double)u;
            }}
        clock_gettime(CLOCK_MONOTONIC, &t1);
        ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec))
             / ((double)repeats * n);
        printf("%.6g ns per evaluation (%d states x %ld repeats)\\n", ns, n, repeats);
        return sink == 12345.6789;
    }}
    for (i = 0; i < n; ++i) {{
        {prefix}_real u = 0;
        int r = {prefix}_u0(states[i], &u);
        if (r >= 0)
            printf("%d %.17g\\n", r, (double)u);
        else
            printf("-1 nan\\n");
    }}
    return 0;
}}
"""
    paths = [out_dir / f"{prefix}.h", out_dir / f"{prefix}.c", out_dir / f"{prefix}_test.c"]
    for path, text in zip(paths, (h, src, test), strict=True):
        path.write_text(text)
    return paths
