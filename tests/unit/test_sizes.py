"""The sizes a reader can hold (issue 16): no Python module of teleop/ over 600 lines, no function over 80 (from its
`def` to its last line, docstring included), no C++ file of the kernel over 900 lines.

What is over and allowed to stay is listed in ALLOWED with the reason; an entry that is no longer over its limit
(or no longer exists) fails too, so the list shrinks as the code does.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "teleop"
KERNEL = PACKAGE / "ik" / "kernel"
MODULE_LINES, FUNCTION_LINES, CPP_LINES = 600, 80, 900

# {qualified name (a module's dotted name, a function's "module:Class.method" / "module:outer.inner"): reason}
ALLOWED: dict[str, str] = {
}


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines) of every function, methods and nested functions included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            name = prefix + node.name
            if not isinstance(node, ast.ClassDef):
                yield name, node.end_lineno - node.lineno + 1
            yield from _functions(node, name + ".")
        else:
            yield from _functions(node, prefix)


def sizes() -> dict[str, tuple[int, int]]:
    """{name: (lines, limit)} of every module, function and kernel C++ file over its limit."""
    over: dict[str, tuple[int, int]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        module = _module_name(path)
        n = len(text.splitlines())
        if n > MODULE_LINES:
            over[module] = (n, MODULE_LINES)
        for name, lines in _functions(ast.parse(text, str(path))):
            if lines > FUNCTION_LINES:
                over[f"{module}:{name}"] = (lines, FUNCTION_LINES)
    for path in sorted(p for p in KERNEL.rglob("*") if p.suffix in (".cpp", ".hpp", ".h", ".cc")):
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > CPP_LINES:
            over[str(path.relative_to(ROOT))] = (n, CPP_LINES)
    return over


def test_no_module_function_or_kernel_file_is_over_its_size():
    over = sizes()
    new = {k: v for k, v in over.items() if k not in ALLOWED}
    assert not new, "over the size limits (split them, or list them in ALLOWED with a reason): " + ", ".join(
        f"{k} ({n} lines > {limit})" for k, (n, limit) in sorted(new.items()))


def test_every_allowed_entry_is_still_over():
    stale = sorted(set(ALLOWED) - set(sizes()))
    assert not stale, f"no longer over their limit (remove them from ALLOWED): {', '.join(stale)}"


def test_the_walk_sees_the_code():
    """The walk finds the package's modules, the kernel's sources and nested functions (a guard against a
    vacuous pass)."""
    assert len(list(PACKAGE.rglob("*.py"))) > 50
    assert any(p.suffix == ".cpp" for p in KERNEL.rglob("*"))
    tree = ast.parse("class A:\n    def f(self):\n        def g():\n            pass\n")
    assert dict(_functions(tree)) == {"A.f": 3, "A.f.g": 2}
