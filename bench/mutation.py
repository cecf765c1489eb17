"""Mutation testing of the grasp models and the pipelines (``make bench``): mutmut's mutants of
``warpgrasp/models/grasping`` and ``warpgrasp/pipelines`` (configured in pyproject.toml), run
against the fast tier; the survivors, with their diffs, go into docs/BENCHMARKS.md.

All ~6,000 mutants would take hours on 2 cores, so a deterministic
sample is run, dealt evenly to the modules (about 6 min for the default 80). ``--sample N``
sets the total (``--sample 0``: all of them)."""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.report import machine, table, write_section

ROOT = Path(__file__).resolve().parents[1]
MUTMUT = [str(Path(sys.executable).with_name("mutmut"))]
LINE = re.compile(r"^\s+(\S+): (.+)$")


def mutmut(*args: str, check: bool = True) -> str:
    out = subprocess.run(
        [*MUTMUT, *args], cwd=ROOT, capture_output=True, text=True, check=False, timeout=7200
    )
    if check and out.returncode not in (0, 1):
        raise RuntimeError(f"mutmut {' '.join(args[:2])} failed ({out.returncode}):\n{out.stderr}")
    return out.stdout


def statuses() -> dict[str, str]:
    return {
        m.group(1): m.group(2)
        for m in map(LINE.match, mutmut("results", "--all", "true").splitlines())
        if m
    }


def module_of(name: str) -> str:
    return re.split(r"\.x[_ǁ]", name, maxsplit=1)[0]


def sample(names: list[str], total: int, seed: int = 0) -> list[str]:
    """``total`` mutants dealt to the modules in turn (a module with fewer gives what it has),
    drawn at random within each module: deterministic for a given set of mutants."""
    by_module: dict[str, list[str]] = defaultdict(list)
    for n in sorted(names):
        by_module[module_of(n)].append(n)
    rng = np.random.default_rng(seed)
    pools = {m: list(rng.permutation(items)) for m, items in sorted(by_module.items())}
    picked: list[str] = []
    while len(picked) < total and any(pools.values()):
        for pool in pools.values():
            if pool and len(picked) < total:
                picked.append(str(pool.pop()))
    return sorted(picked)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sample", type=int, default=80, help="mutants to run (0: all)")
    ap.add_argument("--max-children", type=int, default=2)
    args = ap.parse_args()
    shutil.rmtree(ROOT / "mutants", ignore_errors=True)
    t0 = time.perf_counter()
    # generates every mutant and maps tests to functions; runs none (no name matches)
    mutmut("run", "--max-children", str(args.max_children), "nothing-matches-this")
    everything = statuses()
    chosen = sorted(everything) if args.sample == 0 else sample(list(everything), args.sample)
    mutmut("run", "--max-children", str(args.max_children), *chosen)
    got = statuses()
    wall = time.perf_counter() - t0
    counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for n in chosen:
        counts[module_of(n)][got.get(n, "missing")] += 1
    kinds = ["killed", "survived", "timeout", "no tests", "suspicious"]
    rows = [
        [m.removeprefix("warpgrasp."), sum(c.values())] + [c.get(k, 0) for k in kinds]
        for m, c in sorted(counts.items())
    ]
    total = {k: sum(c.get(k, 0) for c in counts.values()) for k in kinds}
    rows.append(["**all**", len(chosen)] + [total[k] for k in kinds])
    survivors = [n for n in chosen if got.get(n) in ("survived", "no tests")]
    diffs = []
    for n in survivors:
        shown = mutmut("show", n, check=False).strip().splitlines()
        body = "\n".join(line for line in shown if not line.startswith("#"))
        diffs.append(f"`{n}` ({got.get(n)}):\n\n```diff\n{body}\n```")
    text = table(["module", "mutants", *kinds], rows)
    print(text)
    score = total["killed"] / max(1, len(chosen) - total["timeout"])
    write_section(
        "mutation",
        f"""## Mutation testing (`bench/mutation.py`)

Machine: {machine()}. mutmut {mutmut("--version", check=False).split()[-1]} over
`warpgrasp/models/grasping` and `warpgrasp/pipelines` (their covered lines), each mutant run
against the fast tier (`-m "not slow and not e2e"`). Of {len(everything)} mutants, a
deterministic sample of {len(chosen)} spread over the modules ({wall / 60:.0f} min). Killed:
a test failed; survived: every test passed (a gap in the tests, or an equivalent mutant);
timeout: the tests ran far longer than unmutated (not counted as killed); no tests: no
fast-tier test runs that function. Killed {total["killed"]} of the
{len(chosen) - total["timeout"]} that finished ({100 * score:.0f}%).

{text}

### Survivors and untested mutants

{(chr(10) * 2).join(diffs) if diffs else "None in this sample."}
""",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
