"""The README's generated blocks, each between its markers ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``:

- ``results``: one claim per row, from the committed benchmark results (``benchmarks/results/*.json``,
  :mod:`~shield_data.experiments.claims`) and from what ``reproduce`` has filled of the paper's tables
  (``results/summary.json``, the finished cells' sweeps; ``tables.md`` has every cell);
- ``demo``: the line ``make demo`` should end with, from the preset's recorded runs.

``shield-data reproduce --readme-only`` rewrites them; a test checks that the README's blocks are what the
committed JSON renders.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

from shield_data.errors import ConfigError
from shield_data.experiments.claims import Claim, demo_expectation, read_claims
from shield_data.experiments.layout import CELLS_DIR, SUMMARY, TABLES, load_cells, read_json, write_if_changed
from shield_data.experiments.matrix import TABLE1_CONDITIONS, TABLE1_TASKS
from shield_data.experiments.tables import format_rate, mm, setting

BLOCKS = ("demo", "results")
"""The generated blocks; a README must have ``results``' markers, and ``demo``'s where it shows it."""
BENCHMARK_RESULTS = pathlib.Path("benchmarks") / "results"
"""Where the benchmarks' committed results lie, relative to the README."""
REGENERATE = "shield-data reproduce --readme-only"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


README_BEGIN, README_END = markers("results")


def _link(path: pathlib.Path, readme_dir: pathlib.Path) -> str:
    rel = _rel(path, readme_dir)
    return f"[{pathlib.PurePosixPath(rel).name}]({rel})"


def render_claims(claims: list[Claim]) -> str:
    """The results table: one claim per row, its held-out k/n with the Wilson 95% interval, time, hardware,
    date and source file."""
    lines = ["| claim | held out: k/n, % [Wilson 95%] | time | hardware | date | source |",
             "|---|---|---|---|---|---|"]
    for c in claims:
        rate = c.note if c.k is None or c.n is None else format_rate(c.k, c.n) + (f"; {c.note}" if c.note else "")
        name = pathlib.PurePosixPath(c.source).name + ("/" if c.source.endswith("/") else "")
        src = f"[{name}]({c.source})" if c.source else "—"
        lines.append(f"| {c.setting} | {rate or '—'} | {c.time} | {c.hardware} | {c.date} | {src} |")
    return "\n".join(lines)


def _rel(path: pathlib.Path, readme_dir: pathlib.Path) -> str:
    return pathlib.Path(os.path.relpath(path, readme_dir)).as_posix()


def _cells(n: int) -> str:
    return f"{n} cell{'' if n == 1 else 's'}"


def reproduce_claims(summary: list[dict[str, Any]], cells: list[dict[str, Any]], results: pathlib.Path,
                     readme_dir: pathlib.Path) -> list[Claim]:
    """What ``reproduce`` has filled of the paper's tables, a claim per table (``tables.md`` has every cell):
    Table I's and key-lock's worst cell, the headline cell, the spiral's and the trained actors' sweeps."""
    src, cells_src = _rel(results / SUMMARY, readme_dir), _rel(results / CELLS_DIR, readme_dir) + "/"
    out = []
    for table, title in (("table1", "Table I"), ("key-lock", "key-lock")):
        rows = [r for r in summary if r["table"] == table]
        if rows:
            worst = min(rows, key=lambda r: (r["successes"] / max(r["episodes"], 1), r["cell"]))
            out.append(Claim(f"`shield-data reproduce`, {title}: {_cells(len(rows))} ({setting(rows)}); the worst, "
                             f"{worst['cell']} (its selected actor)", worst["successes"], worst["episodes"],
                             source=src))
    out += [Claim(f"the headline cell: {r['source']}'s selected actor, {r['episodes']:,} held-out episodes",
                  r["successes"], r["episodes"], source=src) for r in summary if r["table"] == "headline"]
    base = [c for c in cells if c["kind"] == "baseline"]
    if base:
        conds = [c for c in TABLE1_CONDITIONS if any(b["cell"]["condition"] == c for b in base)]
        solved = {(b["cell"]["task"], b["cell"]["condition"]): b["sweep"]["spiral"].get("largest_solved_m")
                  for b in base}
        tasks = sorted({t for t, _ in solved}, key=lambda t: (TABLE1_TASKS + (t,)).index(t))
        note = "; ".join(f"{t} " + " / ".join(mm(solved[(t, c)]) if (t, c) in solved else "—" for c in conds)
                         for t in tasks)
        out.append(Claim(f"the spiral under the vendors' grid protocol ({setting([b['cell'] for b in base])}): the "
                         f"largest offset solved 10/10 at every point, {' / '.join(conds)}", None, None, note=note,
                         source=cells_src))
    ratios = [r["sweep"]["ratio"] for r in summary if r.get("sweep", {}).get("ratio") is not None]
    if ratios:
        out.append(Claim(f"the trained actors under the same protocol: their largest solved offset over the "
                         f"spiral's, {_cells(len(ratios))}", None, None, note=f"{min(ratios):.2f}–{max(ratios):.2f}",
                         source=src))
    return out


def render_demo(expect: dict[str, Any] | None, source: str) -> str:
    """The line ``make demo`` should end with."""
    if expect is None:
        return "It ends with a results table of the trained policy, the demonstrator and the spiral."
    k0, k1 = expect["k"]
    ks = f"{k0}/{expect['n']}" if k0 == k1 else f"{k0}–{k1} of {expect['n']}"
    return (f"It ends with a results table: expect the trained policy at **{ks}** held-out successes after "
            f"about **{expect['median_min']:.1f} min** of training ({expect['min_min']:.1f}–"
            f"{expect['max_min']:.1f} min over the preset's {expect['runs']} recorded runs, {source}), beside the "
            "scripted demonstrator and the spiral on the same episodes.")


def render_blocks(readme_dir: pathlib.Path, results: pathlib.Path) -> dict[str, str]:
    """Each block's content, from ``readme_dir/benchmarks/results/*.json`` and ``results/`` (reproduce's
    ``--out``: its ``summary.json`` and ``cells/``)."""
    readme_dir, results = pathlib.Path(readme_dir), pathlib.Path(results)
    bench = readme_dir / BENCHMARK_RESULTS
    summary = read_json(results / SUMMARY) if (results / SUMMARY).is_file() else []
    claims = read_claims(bench, readme_dir) + reproduce_claims(summary, load_cells(results), results, readme_dir)
    tables = (f" Every cell of `shield-data reproduce`: [{TABLES}]({_rel(results / TABLES, readme_dir)})."
              if (results / TABLES).is_file() else "")
    head = (f"Generated by `{REGENERATE}` from the committed results: every figure is in the file named on its "
            f"row.{tables}")
    if not claims:
        head = ("No results yet: `shield-data reproduce --standard --readme README.md` writes the paper's tables "
                "here ([docs/reproduce.md](docs/reproduce.md)).")
    return {"results": head + ("\n\n" + render_claims(claims) if claims else ""),
            "demo": render_demo(demo_expectation(bench), _link(bench / "demo_preset.json", readme_dir))}


def _spans(text: str, name: str) -> tuple[int, int] | None:
    """Where block ``name``'s content lies in ``text`` (None: no markers)."""
    begin, end = markers(name)
    if begin not in text and end not in text:
        return None
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ConfigError("--readme", "markers", f"needs one {begin} followed by one {end}")
    return text.index(begin) + len(begin), text.index(end)


def readme_section(text: str, name: str = "results") -> str:
    """What lies between the README's markers of block ``name`` (stripped)."""
    span = _spans(text, name)
    if span is None:
        begin, end = markers(name)
        raise ConfigError("--readme", "markers", f"needs one {begin} followed by one {end}")
    return text[span[0]:span[1]].strip()


def update_readme(path: pathlib.Path, results: pathlib.Path) -> bool:
    """Replace each generated block of the README at ``path`` (``results`` is required, the others are
    filled where their markers are) with :func:`render_blocks`'; whether the file changed."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("--readme", str(path), "no such file")
    text = path.read_text()
    readme_section(text, "results")
    blocks = render_blocks(path.parent, results)
    for name in BLOCKS:
        span = _spans(text, name)
        if span is not None:
            text = f"{text[:span[0]]}\n{blocks[name]}\n{text[span[1]:]}"
    return write_if_changed(path, text)
