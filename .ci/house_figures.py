"""The house's figures (issue 12): modules of edge/ over 500 lines and the longest functions of
edge/, export/ and hil_sim/ (tests and benchmarks aside). Exit 1 when either limit is broken.

    python .ci/house_figures.py            # the figures; run from the repo root
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MODULE_LIMIT_LINES = 500
FUNCTION_LIMIT_LINES = 80


def main() -> int:
    root = Path(__file__).resolve().parents[1]
    modules = sorted(((len(p.read_text().splitlines()), str(p.relative_to(root))) for p in (root / "edge").rglob("*.py")),
                     reverse=True)
    functions = []
    for package in ("edge", "export", "hil_sim"):
        for path in (root / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    functions.append((node.end_lineno - node.lineno + 1, f"{path.relative_to(root)}:{node.lineno} {node.name}"))
    functions.sort(reverse=True)
    print(f"edge/ modules: {len(modules)}, {sum(n for n, _ in modules)} lines; over {MODULE_LIMIT_LINES}: "
          f"{sum(n > MODULE_LIMIT_LINES for n, _ in modules)}; largest:")
    for n, name in modules[:5]:
        print(f"  {n:5d}  {name}")
    print(f"functions in edge/, export/, hil_sim/: {len(functions)}; over {FUNCTION_LIMIT_LINES} lines: "
          f"{sum(n > FUNCTION_LIMIT_LINES for n, _ in functions)}; longest:")
    for n, name in functions[:5]:
        print(f"  {n:5d}  {name}")
    broken = any(n > MODULE_LIMIT_LINES for n, _ in modules) or any(n > FUNCTION_LIMIT_LINES for n, _ in functions)
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
