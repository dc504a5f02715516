"""The shape of ``shield_data/training`` and ``shield_data/experiments`` (issue 21's rules): light packages with a one-line docstring, modules
of at most 500 lines, classes of at most 15 methods, every config parameter typed, and no block of six or more
lines written twice."""

from __future__ import annotations

import ast
import collections
import pathlib
import re

PACKAGE = pathlib.Path(__file__).resolve().parents[2] / "shield_data"
TRAINING = PACKAGE / "training"
MODULES = sorted([*TRAINING.rglob("*.py"), *(PACKAGE / "experiments").rglob("*.py")])
"""training/ and the experiments above it (the package-shape test holds training's subpackages only)."""


def _tree(path: pathlib.Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def test_each_package_has_a_light_init_with_a_one_line_docstring() -> None:
    packages = [TRAINING, *sorted(p for p in TRAINING.rglob("*") if p.is_dir() and any(p.glob("*.py")))]
    for pkg in packages:
        init = pkg / "__init__.py"
        assert init.is_file(), f"{pkg} has no __init__.py"
        body = _tree(init).body
        assert len(body) == 1 and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant), init
        doc = body[0].value.value
        assert isinstance(doc, str) and doc.strip() and "\n" not in doc.strip(), init


def test_no_module_is_over_500_lines() -> None:
    long = {str(p.relative_to(PACKAGE)): n for p in MODULES if (n := len(p.read_text().splitlines())) > 500}
    assert not long, long


def test_no_class_has_more_than_15_methods() -> None:
    big = {}
    for p in MODULES:
        for node in ast.walk(_tree(p)):
            if isinstance(node, ast.ClassDef):
                n = sum(isinstance(b, (ast.FunctionDef, ast.AsyncFunctionDef)) for b in node.body)
                if n > 15:
                    big[f"{p.relative_to(PACKAGE)}:{node.name}"] = n
    assert not big, big


def test_every_config_parameter_is_typed() -> None:
    """No ``cfg: Any`` (nor an untyped ``cfg``): a config is a ``TrainConfig`` or one of its parts."""
    loose = []
    for p in MODULES:
        for node in ast.walk(_tree(p)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for a in [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]:
                    if a.arg in ("cfg", "config") and (a.annotation is None or ast.unparse(a.annotation) == "Any"):
                        loose.append(f"{p.relative_to(PACKAGE)}:{node.lineno} {node.name}({a.arg})")
    assert not loose, loose


def _code_lines(path: pathlib.Path) -> list[tuple[int, str]]:
    """The module's lines that carry code, whitespace-normalised (no blank, comment or import lines)."""
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        s = re.sub(r"\s+", " ", line.strip())
        if s and not s.startswith(("#", "import ", "from ")):
            out.append((i, s))
    return out


def repeated_blocks(paths: list[pathlib.Path], n: int = 6) -> dict[tuple[str, ...], list[str]]:
    """Every run of ``n`` code lines that appears more than once (in one module or across modules)."""
    where = collections.defaultdict(list)
    for p in paths:
        lines = _code_lines(p)
        for j in range(len(lines) - n + 1):
            block = tuple(s for _, s in lines[j:j + n])
            if sum(len(s) > 3 for s in block) >= n - 2:  # not a run of closing brackets and quotes
                where[block].append(f"{p.name}:{lines[j][0]}")
    return {b: w for b, w in where.items() if len(w) > 1}


def test_no_block_of_six_lines_is_written_twice() -> None:
    found = repeated_blocks(MODULES)
    assert not found, "\n\n".join(f"{', '.join(w)}:\n  " + "\n  ".join(b) for b, w in found.items())


def test_the_repeat_finder_sees_a_copied_block(tmp_path) -> None:
    body = "".join(f"    x{i} = f({i})\n" for i in range(6))
    (tmp_path / "a.py").write_text("def a():\n" + body)
    (tmp_path / "b.py").write_text("import os\n\ndef b():\n    # a comment\n" + body.replace("    ", "        "))
    (tmp_path / "c.py").write_text("def c():\n" + body.replace("f(5)", "g(5)"))
    found = repeated_blocks(sorted(tmp_path.glob("*.py")))
    assert list(found.values()) == [["a.py:2", "b.py:5"]]
