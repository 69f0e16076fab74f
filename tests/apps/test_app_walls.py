"""The wall the design draws around the apps: nothing under ``edge/apps`` imports ``hil_sim``, not even
lazily (no ``import hil_sim…`` anywhere in a module, no ``"hil_sim.x"`` module name in a string for
``importlib``). The ``edge`` command's face (``edge.cli``) is the one place that reaches it, for ``--sim``.
Docstrings may name ``hil_sim`` modules (they say where the HIL half lives)."""

from __future__ import annotations

import ast
import os
import re

APPS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "edge", "apps")
#: A dotted hil_sim module path in a string (what importlib.import_module would take).
MODULE_NAME = re.compile(r"\bhil_sim\.\w")


def _docstrings(tree: ast.AST) -> set[int]:
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                if isinstance(first.value.value, str):
                    found.add(id(first.value))
    return found


def _hil_sim_references(path: str) -> list[str]:
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), filename=path)
    docstrings = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name.split(".")[0] == "hil_sim"]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "hil_sim":
            found.append(f"line {node.lineno}: from {node.module} import …")
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
              and MODULE_NAME.search(node.value)):
            found.append(f"line {node.lineno}: string {node.value!r}")
    return found


def test_no_module_under_edge_apps_imports_hil_sim():
    offenders = {}
    for root, _, files in os.walk(APPS_DIR):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(root, name)
                found = _hil_sim_references(path)
                if found:
                    offenders[os.path.relpath(path, APPS_DIR)] = found
    assert offenders == {}, f"edge/apps must not reach hil_sim (the edge command's face does, for --sim): {offenders}"
