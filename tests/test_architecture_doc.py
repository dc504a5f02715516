"""docs/architecture.md's layout table lists every module of ``shield_data`` (a package by its folder), each
with its one line, and nothing that is gone."""

from __future__ import annotations

import pathlib
import re

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = REPO / "shield_data"
DOC = REPO / "docs" / "architecture.md"


def package_modules(package: pathlib.Path) -> set[str]:
    """Every module, as the table names it: ``training/system/run.py``; a package's ``__init__`` by its folder."""
    out = set()
    for p in package.rglob("*.py"):
        rel = p.relative_to(package)
        out.add("__init__.py" if str(rel) == "__init__.py" else
                f"{rel.parent.as_posix()}/" if p.name == "__init__.py" else rel.as_posix())
    return out


def documented(text: str) -> dict[str, str]:
    """The layout table's rows: module -> its line."""
    rows = re.findall(r"^\| `([^`]+)` \| (.*?) \|$", text.split("## Layout", 1)[1], flags=re.M)
    return dict(rows)


def test_every_module_is_in_the_layout_table() -> None:
    rows = documented(DOC.read_text())
    modules = package_modules(PACKAGE)
    missing, gone = sorted(modules - set(rows)), sorted(set(rows) - modules)
    assert not missing, f"docs/architecture.md's layout table lacks {missing}"
    assert not gone, f"docs/architecture.md's layout table names modules that are gone: {gone}"
    assert all(line.strip() and "\n" not in line for line in rows.values())


def test_the_checker_sees_a_missing_module(tmp_path) -> None:
    for rel in ("__init__.py", "a.py", "sub/__init__.py", "sub/b.py"):
        (tmp_path / "pkg" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "pkg" / rel).write_text("")
    assert package_modules(tmp_path / "pkg") == {"__init__.py", "a.py", "sub/", "sub/b.py"}
    rows = documented("## Layout\n\n| module | role |\n|---|---|\n| `a.py` | one |\n| `sub/` | two |\n")
    assert rows == {"a.py": "one", "sub/": "two"}
