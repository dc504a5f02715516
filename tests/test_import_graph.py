"""The import graph of ``shield_data``: no cycle between modules or between packages, and imports only downward.

Every module is parsed with ``ast``; every import counts wherever it is written (module level, inside a
function, under ``if TYPE_CHECKING``), relative forms included (``from . import x``, ``from ..a import b``),
and so does a string constant that is a module name (``importlib.import_module("shield_data.x")``, a
gymnasium entry point ``"shield_data.x:Cls"``, the CLI's ``_from("shield_data.x", ...)``): lazy imports are
still edges. ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``.
Importing a submodule also runs its parent packages' ``__init__``; those implicit edges are not drawn (every
module would then reach ``shield_data/__init__.py``, which imports ``sim_collect`` to register the gymnasium
ids, and every cycle would run through it), but the ``__init__`` files' own imports are edges like any other.

Layers, bottom up (a unit is a top-level module or subpackage of ``shield_data``)::

    foundation   errors schema episode geometry progress card_templates (cards)   import each other only
                 executors files
    logs                                                                            foundation
    sim_collect                                                                     foundation, logs
    datasets                                                                        the above
    converters check training                                                       the above and each other
    experiments                                                                     the above
    viz demo cli progress_render                                                    anything

``shield_data/__init__.py`` itself may import the foundation and ``sim_collect`` (the GL default and the
gymnasium registration), nothing else.

Inside ``training`` its own units (a module or subpackage of it) are ranked the same way, bottom up::

    run_dir                                          the run directory's names (light)
    data                                             replay, the road into it, demos, features, VAE
    agents                                           the learners, their networks and files
    acting                                           the policy, the actor, its corrector, the curricula
    config                                           TrainConfig
    system                                           the run, the loops, their processes
    train population evaluate report model_card      the entry points and readers of a run: each other too
"""

from __future__ import annotations

import ast
import dataclasses
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "shield_data"

FOUNDATION = ("errors", "schema", "episode", "geometry", "progress", "card_templates", "cards", "executors",
              "files")
LAYERS: dict[str, int] = {
    **dict.fromkeys(FOUNDATION, 0),
    "logs": 1,
    "sim_collect": 2,
    "datasets": 3,
    **dict.fromkeys(("converters", "check", "training"), 4),
    "experiments": 5,
    **dict.fromkeys(("viz", "demo", "cli", "progress_render"), 6),
}
"""Rank of each unit: a unit imports units of lower rank, and of its own rank only where the rank is shared
by design (the foundation, the stage of converters/check/training, the top)."""
SHARED_RANKS = {0, 4, 6}
ROOT = "__init__"
"""The unit of ``shield_data/__init__.py``."""
ROOT_MAY_IMPORT = {*FOUNDATION, "sim_collect"}
TRAINING_LAYERS: dict[str, int] = {
    "run_dir": 0,
    "data": 1,
    "agents": 2,
    "acting": 3,
    "config": 4,
    "system": 5,
    **dict.fromkeys(("train", "population", "evaluate", "report", "model_card"), 6),
}
"""Rank of each unit inside ``shield_data.training`` (see the module doc); the top one is shared."""
TRAINING_SHARED_RANKS = {6}


@dataclasses.dataclass(frozen=True)
class Edge:
    """One import: ``src`` imports ``dst`` (module names), written at ``path:line``."""

    src: str
    dst: str
    path: str
    line: int

    def __str__(self) -> str:
        return f"{self.src} -> {self.dst} ({self.path}:{self.line})"


def module_names(package_dir: pathlib.Path) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every ``.py`` under the package (``__init__`` names its package)."""
    top = package_dir.name
    out = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(package_dir).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join([top, *parts])] = path
    return out


def _is_package(name: str, modules: dict[str, pathlib.Path]) -> bool:
    return modules[name].name == "__init__.py"


def _resolve(name: str, modules: dict[str, pathlib.Path]) -> str | None:
    """The module ``name`` refers to: itself, else its longest prefix that is a module (an attribute path)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def _string_target(node: ast.AST, top: str) -> str | None:
    """A string constant that is a module name, ``"shield_data.x"`` or ``"shield_data.x:attr"`` (a lazy import)."""
    if not (isinstance(node, ast.Constant) and isinstance(node.value, str)):
        return None
    mod, _, attr = node.value.partition(":")
    if not (mod == top or mod.startswith(top + ".")) or not all(p.isidentifier() for p in mod.split(".")):
        return None
    if attr and not all(p.isidentifier() for p in attr.split(".")):
        return None
    return mod


def import_edges(package_dir: pathlib.Path) -> tuple[dict[str, pathlib.Path], list[Edge]]:
    """Every module of the package and every import edge between two of its modules."""
    modules = module_names(package_dir)
    top = package_dir.name
    edges: list[Edge] = []
    for mod, path in modules.items():
        rel = str(path.relative_to(package_dir.parent))
        tree = ast.parse(path.read_text(), filename=str(path))
        # the package a relative import is relative to
        here = mod if _is_package(mod, modules) else mod.rpartition(".")[0]
        targets: list[tuple[str, int]] = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets += [(a.name, node.lineno) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base_parts = here.split(".")
                    if node.level > 1:
                        base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    targets.append((sub if sub in modules else base, node.lineno))
            elif (t := _string_target(node, top)) is not None and t in modules and t != top:
                targets.append((t, node.lineno))  # exact module names only ("shield_data.episode_start" is not)
        for name, line in targets:
            if name != top and not name.startswith(top + "."):
                continue
            dst = _resolve(name, modules)
            if dst is not None and dst != mod:
                edges.append(Edge(mod, dst, rel, line))
    return modules, edges


def unit_of(module: str) -> str:
    """The top-level module or subpackage a module belongs to (``ROOT`` for the package's ``__init__``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ROOT


def _sccs(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components (Tarjan), each sorted; only those with a cycle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _cycle_through(start: str, graph: dict[str, set[str]], members: set[str]) -> list[str]:
    """A shortest cycle start -> ... -> start inside one component (breadth first)."""
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph.get(v, ())):
                if w not in members:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [*reversed(path), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return [start, start]


def cycles(edges: list[Edge], key=lambda m: m) -> list[str]:
    """One readable chain per cycle of the graph of ``key(module)``, each hop with the import that makes it."""
    graph: dict[str, set[str]] = {}
    witness: dict[tuple[str, str], Edge] = {}
    for e in edges:
        a, b = key(e.src), key(e.dst)
        if a == b:
            continue
        graph.setdefault(a, set()).add(b)
        witness.setdefault((a, b), e)
    out = []
    for comp in _sccs(graph):
        seen: set[frozenset[tuple[str, str]]] = set()
        for node in comp:  # a shortest cycle through each member, each cycle once
            chain = _cycle_through(node, graph, set(comp))
            hops = list(zip(chain, chain[1:]))
            if frozenset(hops) in seen:
                continue
            seen.add(frozenset(hops))
            where = "; ".join(str(witness[h]) for h in hops)
            out.append(f"{' -> '.join(chain)}  [{where}]" + (f"  (in: {', '.join(comp)})" if len(comp) > 2 else ""))
    return out


def layering_violations(edges: list[Edge]) -> list[str]:
    """Every import that goes up a layer or sideways where the layer does not share, and every unknown unit."""
    out = []
    for e in edges:
        a, b = unit_of(e.src), unit_of(e.dst)
        if a == b or b == ROOT:
            continue
        if a == ROOT:
            if b not in ROOT_MAY_IMPORT:
                out.append(f"shield_data/__init__.py may import only the foundation and sim_collect: {e}")
            continue
        for u in (a, b):
            if u not in LAYERS:
                out.append(f"unit {u!r} has no layer (add it to LAYERS in tests/test_import_graph.py): {e}")
        if a in LAYERS and b in LAYERS:
            ra, rb = LAYERS[a], LAYERS[b]
            if rb > ra or (rb == ra and ra not in SHARED_RANKS):
                out.append(f"{a} (layer {ra}) must not import {b} (layer {rb}): {e}")
    return sorted(set(out))


def training_unit_of(module: str) -> str | None:
    """The unit inside ``shield_data.training`` a module belongs to (None: outside it, or its ``__init__``)."""
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[1] == "training" else None


def training_key(module: str) -> str:
    """``training.UNIT`` for a module inside ``training``, the module itself elsewhere (for ``cycles``)."""
    u = training_unit_of(module)
    return module if u is None else f"training.{u}"


def training_layering_violations(edges: list[Edge]) -> list[str]:
    """Every import between units of ``training`` that goes up or sideways outside the shared top rank, and
    every unit of it without a rank."""
    out = []
    for e in edges:
        a, b = training_unit_of(e.src), training_unit_of(e.dst)
        if a is None or b is None or a == b:
            continue
        for u in (a, b):
            if u not in TRAINING_LAYERS:
                out.append(f"training unit {u!r} has no layer (add it to TRAINING_LAYERS in "
                           f"tests/test_import_graph.py): {e}")
        if a in TRAINING_LAYERS and b in TRAINING_LAYERS:
            ra, rb = TRAINING_LAYERS[a], TRAINING_LAYERS[b]
            if rb > ra or (rb == ra and ra not in TRAINING_SHARED_RANKS):
                out.append(f"training.{a} (layer {ra}) must not import training.{b} (layer {rb}): {e}")
    return sorted(set(out))


# ------------------------------------------------------------------------------------- the real package
@pytest.fixture(scope="module")
def edges() -> list[Edge]:
    return import_edges(PACKAGE)[1]


def test_no_cycle_between_modules(edges) -> None:
    found = cycles(edges)
    assert not found, "import cycles between modules:\n" + "\n".join(found)


def test_no_cycle_between_packages(edges) -> None:
    found = cycles(edges, key=unit_of)
    assert not found, "import cycles between packages:\n" + "\n".join(found)


def test_imports_go_only_downward(edges) -> None:
    bad = layering_violations(edges)
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_graph_sees_the_package() -> None:
    modules, edges = import_edges(PACKAGE)
    assert {"shield_data", "shield_data.errors", "shield_data.sim_collect.env", "shield_data.cli"} <= set(modules)
    pairs = {(e.src, e.dst) for e in edges}
    assert ("shield_data.sim_collect.env", "shield_data.sim_collect.tasks") in pairs
    assert ("shield_data", "shield_data.sim_collect.registration") in pairs
    # a gymnasium entry point is a (lazy) import edge
    assert ("shield_data.sim_collect.registration", "shield_data.sim_collect.env") in pairs
    units = {unit_of(m) for m in modules} - {ROOT}
    assert units <= set(LAYERS), f"units without a layer: {sorted(units - set(LAYERS))}"


def test_training_imports_go_only_downward(edges) -> None:
    bad = training_layering_violations(edges)
    assert not bad, "imports against training's layering:\n" + "\n".join(bad)


def test_no_cycle_between_training_units(edges) -> None:
    found = [c for c in cycles(edges, key=training_key) if "training." in c]
    assert not found, "import cycles between training's units:\n" + "\n".join(found)


def test_the_graph_sees_trainings_units() -> None:
    modules, edges = import_edges(PACKAGE)
    units = {u for m in modules if (u := training_unit_of(m)) is not None}
    assert {"agents", "data", "acting", "system", "config", "run_dir"} <= units <= set(TRAINING_LAYERS), units
    pairs = {(e.src, e.dst) for e in edges}
    assert ("shield_data.training.system.run", "shield_data.training.config") in pairs
    assert ("shield_data.training.agents.ddpg", "shield_data.training.data.replay") in pairs


# --------------------------------------------------------------------------- the checker on a fake package
def _write(root: pathlib.Path, files: dict[str, str]) -> pathlib.Path:
    for rel, text in files.items():
        p = root / "shield_data" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root / "shield_data"


def test_checker_finds_local_relative_and_string_import_cycles(tmp_path) -> None:
    pkg = _write(tmp_path, {
        "__init__.py": "from shield_data.sim_collect import registration\n",
        "errors.py": "",
        "sim_collect/__init__.py": "",
        "sim_collect/registration.py": "ENTRY = 'shield_data.sim_collect.env:Env'\ndef r(g):\n    g(entry_point=ENTRY)\n",
        "sim_collect/env.py": "from . import tasks\n",
        "sim_collect/tasks.py": "def f():\n    from .env import Env\n",
        "converters/__init__.py": "from shield_data.converters.card import x\n",
        "converters/card.py": "def g():\n    import shield_data.converters.writer\n",
        "converters/writer.py": "from ..converters import card\nfrom shield_data import errors\n",
        "training/__init__.py": "",
        "training/loop.py": "def h():\n    from shield_data.converters import card\n",
        "converters/pub.py": "import importlib\ndef k():\n    importlib.import_module('shield_data.training.loop')\n",
        "logs/__init__.py": "from shield_data.sim_collect.env import Env\n",
        "cli.py": "import shield_data.demo\n",
        "demo.py": "def main():\n    from shield_data import cli\n",
    })
    modules, edges = import_edges(pkg)
    mod_cycles = cycles(edges)
    text = "\n".join(mod_cycles)
    assert "shield_data.sim_collect.env -> shield_data.sim_collect.tasks -> shield_data.sim_collect.env" in text
    assert "shield_data.converters.card -> shield_data.converters.writer -> shield_data.converters.card" in text
    assert "shield_data.cli -> shield_data.demo -> shield_data.cli" in text
    assert "shield_data/sim_collect/tasks.py:2" in text  # the function-local import, with its line
    pkg_cycles = "\n".join(cycles(edges, key=unit_of))
    assert "converters -> training -> converters" in pkg_cycles
    bad = "\n".join(layering_violations(edges))
    assert "logs (layer 1) must not import sim_collect (layer 2)" in bad
    assert "converters (layer 4)" not in bad  # converters <-> training is a cycle, not a layering fault
    # the entry-point string and the plain `from shield_data import errors` are edges too
    pairs = {(e.src, e.dst) for e in edges}
    assert ("shield_data.sim_collect.registration", "shield_data.sim_collect.env") in pairs
    assert ("shield_data.converters.writer", "shield_data.errors") in pairs
    assert ("shield_data", "shield_data.sim_collect.registration") in pairs


def test_checker_passes_a_clean_layered_package(tmp_path) -> None:
    pkg = _write(tmp_path, {
        "__init__.py": "from shield_data.sim_collect import registration\n",
        "errors.py": "",
        "schema.py": "from shield_data.errors import E\n",
        "logs/__init__.py": "from .writer import W\n",
        "logs/writer.py": "from shield_data import schema\n",
        "sim_collect/__init__.py": "",
        "sim_collect/registration.py": "",
        "sim_collect/collector.py": "from shield_data.logs import W\n",
        "cli.py": "def main():\n    from shield_data.sim_collect import collector\n",
    })
    _, edges = import_edges(pkg)
    assert cycles(edges) == [] and cycles(edges, key=unit_of) == [] and layering_violations(edges) == []


def test_checker_ranks_trainings_units(tmp_path) -> None:
    pkg = _write(tmp_path, {
        "__init__.py": "",
        "training/__init__.py": "",
        "training/run_dir.py": "",
        "training/data/__init__.py": "",
        "training/data/replay.py": "from shield_data.training import run_dir\n",
        "training/agents/__init__.py": "",
        "training/agents/ddpg.py": "from shield_data.training.data.replay import R\n"
                                   "def f():\n    from shield_data.training.system import run\n",
        "training/system/__init__.py": "",
        "training/system/run.py": "from shield_data.training.agents import ddpg\n",
        "training/train.py": "from shield_data.training.system.run import Run\nfrom shield_data.training import report\n",
        "training/report.py": "from shield_data.training import train\n",
        "training/extra.py": "from shield_data.training.data import replay\n",
    })
    _, edges = import_edges(pkg)
    bad = "\n".join(training_layering_violations(edges))
    assert "training.agents (layer 2) must not import training.system (layer 5)" in bad
    assert "shield_data/training/agents/ddpg.py:3" in bad  # the function-local import, with its line
    assert "training unit 'extra' has no layer" in bad
    assert "training.train" not in bad.replace("training unit", "")  # the top rank imports sideways
    assert "training.agents -> training.system -> training.agents" in "\n".join(cycles(edges, key=training_key))
