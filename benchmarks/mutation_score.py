"""Mutation score of the device core per module: how many small code changes the tests notice.

    python benchmarks/mutation_score.py                       # run everything in scope, then the table
    python benchmarks/mutation_score.py --only bundle control # some packages (riskiest first by default)
    python benchmarks/mutation_score.py --only edge.control.handoff.slot  # one module
    python benchmarks/mutation_score.py --report                # the table of the last run(s), no run
    python benchmarks/mutation_score.py --report --survivors    # also list each unexplained survivor
    python benchmarks/mutation_score.py --rerun-survivors --only control  # re-judge survivors after new tests
    make mutation                                             # the same as the first line

The scope (issue 13, item 22) is ``edge/bundle``, ``edge/control``, ``edge/drivers`` and
``edge/deploy/target``; pyproject's ``[tool.mutmut]`` names it and the test files that judge it
(tests/runtime/test_bundle*.py, tests/control, tests/drivers, tests/deploy, without ``slow``). mutmut 3
copies the tree into the git-ignored ``mutants/``, runs those tests once to record which tests reach which
function, and then runs each mutant against only the tests that reached its function: the narrowest set
that covers it, so a mutant of the PID is judged by the PID's tests, not by the whole suite.

It is a benchmark, never part of ``make test``: a full run is thousands of mutants (about an hour on two
cores). It runs mutmut niced, with ``--max-children`` workers (default 1: the machine is shared); results
are cached in ``mutants/`` by mutmut, so a second run only re-judges mutants whose function or tests
changed, and ``--report`` reads them without running anything.

The table, one row per module and a total per package:

- ``killed``: a test failed (or the mutant crashed the test process); ``timeout``: the tests ran past
  mutmut's limit (an endless loop: detected too); ``survived``: every test passed;
  ``no tests``: no selected test reaches the function; ``not run``: not judged yet (not in this run).
- ``equiv``: survivors explained as equivalent (a change that cannot alter behaviour) in
  benchmarks/mutation_equivalent.md, keyed by mutant name.
- ``score`` = (killed + timeout) / (judged - equiv), where judged excludes ``not run``. Goal: >= 90 %.

Show one mutant's diff with ``mutmut show NAME`` (from the repository root).

A partial run can be carried forward: ``--snapshot FILE`` saves every verdict; after adding tests, re-run
only the survivors (``mutmut run NAME...``) and report with ``--baseline FILE``: a mutant mutmut reset to
"not run" (its function's tests changed) keeps the baseline's verdict: added tests only add kills, and a
survivor not judged again still counts as a survivor.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = ROOT / "mutants"
EQUIVALENT_NOTES = ROOT / "benchmarks" / "mutation_equivalent.md"

# Packages in scope, riskiest first (the bundle reader, the seqlock handoff, PID / failsafe, then the drivers
# and the install target), as mutmut name globs. A module name (edge.x.y) may be given to --only as well.
PACKAGES = {
    "bundle": ["edge.bundle.*"],
    "control": ["edge.control.handoff.*", "edge.control.pid.*", "edge.control.failsafe.*", "edge.control.*"],
    "drivers": ["edge.drivers.mpu6050*", "edge.drivers.can_*", "edge.drivers.*"],
    "deploy-target": ["edge.deploy.target.*"],
}

# mutmut's exit-code meanings (mutmut.stats.status_by_exit_code), folded into this table's columns.
STATUS_BY_EXIT_CODE = {1: "killed", 3: "killed", -11: "killed", -9: "killed", 0: "survived", 5: "no tests",
                       33: "no tests", 36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout",
                       255: "timeout", None: "not run", 34: "not run", 2: "not run"}
COLUMNS = ("total", "killed", "timeout", "survived", "equiv", "no tests", "other", "not run")


def mutmut_globs(selection: list[str]) -> list[str]:
    """The mutmut name globs for packages (keys of PACKAGES) or dotted module names."""
    globs: list[str] = []
    for item in selection:
        if item in PACKAGES:
            globs += PACKAGES[item]
        elif re.fullmatch(r"edge(\.\w+)+", item):
            globs.append(item + ".*")
        else:
            raise SystemExit(f"--only expects one of {', '.join(PACKAGES)} or a module name like "
                             f"edge.control.pid; got {item!r}")
    return globs


def run_mutmut(globs: list[str], max_children: int) -> float:
    """Run mutmut niced over the mutants matching ``globs`` (cached verdicts stand); returns the wall time, s."""
    mutmut = Path(sys.executable).with_name("mutmut")
    command = ["nice", "-n", "10", str(mutmut), "run", "--max-children", str(max_children), *globs]
    print("$", " ".join(command), flush=True)
    started = time.monotonic()
    # Its tests' subprocesses (the handoff's peers, the CLI) must import the mutated copy, not an installed edge.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(command, cwd=ROOT, env=env)
    elapsed_s = time.monotonic() - started
    if proc.returncode != 0:
        raise SystemExit(f"mutmut exited with {proc.returncode} after {elapsed_s:.0f} s: expected 0; its output is "
                         "above (a failing clean run means a test fails without any mutant: fix that first)")
    return elapsed_s


def load_verdicts() -> dict[str, int | None]:
    """Every mutant's exit code from mutmut's cache (``mutants/**/*.py.meta``), by mutant name."""
    verdicts: dict[str, int | None] = {}
    for meta_path in sorted((MUTANTS / "edge").rglob("*.py.meta")):
        verdicts.update(json.loads(meta_path.read_text(encoding="utf-8"))["exit_code_by_key"])
    return verdicts


def load_equivalents() -> set[str]:
    """Mutant names explained as equivalent: each ``### `name` `` heading of mutation_equivalent.md."""
    if not EQUIVALENT_NOTES.exists():
        return set()
    return set(re.findall(r"^###\s+`([^`]+)`", EQUIVALENT_NOTES.read_text(encoding="utf-8"), flags=re.M))


def with_baseline(verdicts: dict[str, int | None], baseline_path: Path) -> dict[str, int | None]:
    """Fill the mutants not judged now with the baseline's verdicts: a test added since cannot make a killed
    mutant survive, and a survivor not judged again still counts as one (pessimistic, never flattering)."""
    baseline = json.loads(baseline_path.read_text(encoding="utf-8"))
    merged = dict(verdicts)
    for name, code in baseline.items():
        if name in merged and merged[name] is None and STATUS_BY_EXIT_CODE.get(code) != "not run":
            merged[name] = code
    return merged


def module_of(mutant_name: str) -> str:
    """``edge.control.pid.x_PID__mutmut_3`` -> ``edge.control.pid`` (the module is what precedes ``x_``)."""
    return re.split(r"\.(?:x_|x\u01c1)", mutant_name, maxsplit=1)[0]


def in_selection(module: str, selection: list[str]) -> bool:
    prefixes = [g.rstrip("*").rstrip(".") for item in selection for g in mutmut_globs([item])]
    return any(module == p or module.startswith(p + ".") or module.startswith(p) for p in prefixes)


def tabulate(verdicts: dict[str, int | None], equivalents: set[str]) -> dict[str, Counter]:
    rows: dict[str, Counter] = {}
    for name, code in verdicts.items():
        row = rows.setdefault(module_of(name), Counter())
        status = STATUS_BY_EXIT_CODE.get(code, "other")
        if status == "survived" and name in equivalents:
            status = "equiv"
        row["total"] += 1
        row[status] += 1
    return rows


def score(row: Counter) -> float | None:
    judged = row["total"] - row["not run"] - row["equiv"]
    return None if judged <= 0 else (row["killed"] + row["timeout"]) / judged


def package_of(module: str) -> str:
    return "deploy-target" if module.startswith("edge.deploy.target") else module.split(".")[1]


def print_table(rows: dict[str, Counter]) -> dict[str, dict]:
    """Print one row per module and one total per package; return the figures (for --json)."""
    header = f"{'module':34s}" + "".join(f"{c:>9s}" for c in COLUMNS) + f"{'score':>8s}"
    print(header)
    print("-" * len(header))
    figures: dict[str, dict] = {}
    by_package: dict[str, Counter] = {}
    for module in sorted(rows, key=lambda m: (list(PACKAGES).index(package_of(m)), m)):
        by_package.setdefault(package_of(module), Counter()).update(rows[module])
    for package, total in by_package.items():
        for module in sorted(m for m in rows if package_of(m) == package):
            figures[module] = _print_row(module, rows[module])
        figures[package] = _print_row(f"= {package}", total)
        print()
    figures["all"] = _print_row("= all", sum(by_package.values(), Counter()))
    return figures


def _print_row(label: str, row: Counter) -> dict:
    value = score(row)
    print(f"{label:34s}" + "".join(f"{row[c]:9d}" for c in COLUMNS)
          + (f"{value * 100:7.1f}%" if value is not None else f"{'-':>8s}"))
    return {**{c: row[c] for c in COLUMNS}, "score": value}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=list(PACKAGES),
                        help=f"packages ({', '.join(PACKAGES)}) or module names (edge.control.pid)")
    parser.add_argument("--max-children", type=int, default=1, help="mutmut's parallel workers (default 1)")
    parser.add_argument("--report", action="store_true", help="only print the table of the cached verdicts")
    parser.add_argument("--survivors", action="store_true", help="list the survivors not explained as equivalent")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--rerun-survivors", action="store_true",
                        help="re-judge only the cached survivors not explained as equivalent (after adding tests)")
    parser.add_argument("--snapshot", type=Path, help="save every mutant's verdict here (for --baseline)")
    parser.add_argument("--baseline", type=Path, help="a --snapshot whose kills stand for mutants not judged now")
    args = parser.parse_args(argv)

    elapsed_s = None
    if args.rerun_survivors:
        # Survivors now, and (with --baseline) the baseline's survivors mutmut has reset since: their tests changed.
        current = load_verdicts()
        known = with_baseline(current, args.baseline) if args.baseline else current
        survivors = sorted(n for n, c in known.items() if c == 0 and current.get(n) in (0, None)
                           and in_selection(module_of(n), args.only) and n not in load_equivalents())
        if survivors:
            elapsed_s = run_mutmut(survivors, args.max_children)
    elif not args.report:
        elapsed_s = run_mutmut(mutmut_globs(args.only), args.max_children)
    verdicts = load_verdicts()
    if args.snapshot:
        args.snapshot.write_text(json.dumps(verdicts, indent=0, sort_keys=True) + "\n", encoding="utf-8")
    if args.baseline:
        verdicts = with_baseline(verdicts, args.baseline)
    verdicts = {n: c for n, c in verdicts.items() if in_selection(module_of(n), args.only)}
    if not verdicts:
        raise SystemExit(f"no mutants in {MUTANTS} for {' '.join(args.only)}: expected a previous run; "
                         "run without --report first")
    equivalents = load_equivalents()
    figures = print_table(tabulate(verdicts, equivalents))
    if elapsed_s is not None:
        print(f"\nmutmut ran {elapsed_s / 60:.1f} min (wall) for {' '.join(args.only)}")
    if args.survivors:
        survivors = sorted(n for n, c in verdicts.items() if c == 0 and n not in equivalents)
        print(f"\n{len(survivors)} survivors not explained in {EQUIVALENT_NOTES.name} (see `mutmut show NAME`):")
        print("\n".join(survivors))
    if args.json:
        args.json.write_text(json.dumps({"elapsed_s": elapsed_s, "modules": figures}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
