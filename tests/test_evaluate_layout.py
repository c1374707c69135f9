"""cmtouch/evaluate's and cmtouch/train's shape: short typed functions of at most six parameters, files under 600 lines,
one import direction, no private imports."""

from __future__ import annotations

import ast
from pathlib import Path

CMTOUCH = Path(__file__).resolve().parents[1] / "cmtouch"
EVALUATE = CMTOUCH / "evaluate"
TRAIN = CMTOUCH / "train"


def _functions(path: Path) -> list[ast.FunctionDef | ast.AsyncFunctionDef]:
    return [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def _params(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> list[ast.arg]:
    a = fn.args
    every = [*a.posonlyargs, *a.args, *a.kwonlyargs, *([a.vararg] if a.vararg else []), *([a.kwarg] if a.kwarg else [])]
    return [p for p in every if p.arg not in ("self", "cls")]


def test_evaluate_and_train_functions_are_short_typed_and_take_few_parameters() -> None:
    problems = []
    for path in sorted([*EVALUATE.glob("*.py"), *TRAIN.glob("*.py")]):
        assert len(path.read_text().splitlines()) <= 600, f"{path.name} is over 600 lines"
        for fn in _functions(path):
            where = f"{path.parent.name}/{path.stem}.{fn.name}"
            params = _params(fn)
            if fn.end_lineno is not None and fn.end_lineno - fn.lineno + 1 > 60:
                problems.append(f"{where}: {fn.end_lineno - fn.lineno + 1} lines")
            if len(params) > 6:
                problems.append(f"{where}: {len(params)} parameters")
            untyped = [p.arg for p in params if p.annotation is None] + (["return"] if fn.returns is None else [])
            if untyped:
                problems.append(f"{where}: untyped {untyped}")
    assert not problems, problems


def test_evaluate_never_imports_report_and_no_module_imports_a_private_name() -> None:
    problems = []
    for path in sorted(CMTOUCH.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom) or not (node.module or "").startswith("cmtouch"):
                continue
            module = node.module or ""
            names = [a.name for a in node.names]
            if path.is_relative_to(EVALUATE) and (module.startswith("cmtouch.report") or
                                                  (module == "cmtouch" and "report" in names)):
                problems.append(f"{path.relative_to(CMTOUCH)}:{node.lineno} imports {module}")
            problems += [f"{path.relative_to(CMTOUCH)}:{node.lineno} imports {module}.{n}" for n in names
                         if n.startswith("_") and not n.startswith("__")]
    assert not problems, problems
