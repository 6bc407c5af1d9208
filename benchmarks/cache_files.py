"""What a cached partition costs on disk and to set up, per scenario, in one run.

For each scenario (a packaged name or a YAML file), in a fresh temporary cache folder:

- the build (``build_seconds``) and the entry's file: its size with the rows stored by their
  sources (cache schema 2) and with every row in full (``dipctl cache export``, the layout of
  schema 1), and the time to read each back (``load_entry``: checksum, rows recomputed);
- the explicit law's set-up (``ExplicitLaw.fast``: the search tree, the rows' order, the
  compiled search loaded), in a fresh process each time: the first one builds the tree and
  keeps it beside the entry (``<key>.tree.h5``), the second reads it back. The tree file's size.

Usage::

    python benchmarks/cache_files.py [SCENARIO ...] [--markdown]

Default scenarios: ``paper-case1`` (19 regions, no tree) and ``both-constraints-case1``
(1,627 regions). A YAML file with ``regions.coverage: 0.9999`` gives the 16,657-region one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SETUP = """
import json, sys, time
from dipctl.explicit import explicit_law
from dipctl.scenario import load_scenario
law = explicit_law(load_scenario(sys.argv[1]), sys.argv[2])
t = time.perf_counter()
fast = law.fast
print(json.dumps({"seconds": time.perf_counter() - t, "uses_tree": fast.uses_tree}))
"""


def _setup_seconds(scenario, folder):
    """(seconds, uses_tree) of ``ExplicitLaw.fast`` in a fresh process."""
    out = subprocess.run([sys.executable, "-c", _SETUP, scenario, str(folder)], check=True,
                         capture_output=True, text=True, env={**os.environ,
                                                             "OMP_NUM_THREADS": "1"})
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    return doc["seconds"], doc["uses_tree"]


def measure(scenario):
    from dipctl import cache
    from dipctl.explicit import build_partition
    from dipctl.scenario import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cache"
        res = build_partition(load_scenario(scenario), folder)
        entry = cache.load_entry(res.path)
        (Path(tmp) / "full").mkdir()
        full = cache.export_entry(entry, Path(tmp) / "full" / res.path.name)
        loads = {}
        for name, path in (("sources", res.path), ("full", full)):
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                cache.load_entry(path)
                best = min(best, time.perf_counter() - t)
            loads[name] = best
        first, uses_tree = _setup_seconds(scenario, folder)
        second, _ = _setup_seconds(scenario, folder)
        tree = cache.derived_path(res.path, "tree")
        return {
            "scenario": Path(scenario).stem,
            "regions": int(res.partition.n_regions),
            "build_s": float(res.partition.stats.get("build_seconds", float("nan"))),
            "file_MB": res.path.stat().st_size / 1e6,
            "full_MB": full.stat().st_size / 1e6,
            "load_s": loads["sources"],
            "load_full_s": loads["full"],
            "setup_first_s": first,
            "setup_again_s": second,
            "tree_MB": tree.stat().st_size / 1e6 if tree.exists() else None,
            "uses_tree": uses_tree,
        }


def _table(rows, markdown):
    cols = ["scenario", "regions", "build_s", "file_MB", "full_MB", "load_s", "load_full_s",
            "setup_first_s", "setup_again_s", "tree_MB"]

    def cell(v):
        if v is None:
            return "-"
        return f"{v:,}" if isinstance(v, int) else (f"{v:.2f}" if isinstance(v, float) else v)

    lines = [[c for c in cols]] + [[cell(r[c]) for c in cols] for r in rows]
    if markdown:
        out = ["| " + " | ".join(lines[0]) + " |", "|" + "---|" * len(cols)]
        out += ["| " + " | ".join(line) + " |" for line in lines[1:]]
        return "\n".join(out)
    widths = [max(len(line[i]) for line in lines) for i in range(len(cols))]
    return "\n".join("  ".join(v.rjust(w) for v, w in zip(line, widths, strict=True))
                     for line in lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="*", default=["paper-case1", "both-constraints-case1"])
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = [measure(s) for s in args.scenarios]
    print(_table(rows, args.markdown))


if __name__ == "__main__":
    main()
