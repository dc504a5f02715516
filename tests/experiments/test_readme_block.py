"""The README as a product page: under 120 lines, its generated blocks exactly what the committed JSON renders,
its Python names real; the claims readers (known kinds, a file's own claims list, unknown kinds and
sub-directories skipped), the blocks' markers and ``reproduce --readme-only``."""

from __future__ import annotations

import importlib
import json
import re
import shutil

import pytest
from reproduce_helpers import REPO

from shield_data.cli import main
from shield_data.errors import ConfigError
from shield_data.experiments.claims import ClaimError, read_claims
from shield_data.experiments.layout import read_json
from shield_data.experiments.readme_block import (
    BLOCKS,
    README_BEGIN,
    README_END,
    markers,
    readme_section,
    render_blocks,
    update_readme,
)

README = REPO / "README.md"
BENCH = REPO / "benchmarks" / "results"


# ------------------------------------------------------------------------------------------- the README
def test_the_readme_is_under_120_lines() -> None:
    assert len(README.read_text().splitlines()) < 120


def test_the_readmes_blocks_are_what_the_committed_json_renders() -> None:
    """Each generated block equals the generator's output from benchmarks/results/*.json and results/: a
    figure edited by hand, or a results file changed without regenerating, fails here."""
    text = README.read_text()
    blocks = render_blocks(REPO, REPO / "results")
    for name in BLOCKS:
        assert readme_section(text, name) == blocks[name].strip(), name


def test_the_claims_are_the_committed_runs() -> None:
    """The rows pick the runs they claim: the demo preset's runs as it is (one training seed, two validation
    rounds) and learn_3mm's latest protocol, each seed's first run (a rerun never replaces it)."""
    claims = {c.setting.split(":")[0]: c for c in read_claims(BENCH, REPO)}
    demo = read_json(BENCH / "demo_preset.json")["runs"]
    runs = [r for r in demo if r.get("train_seeds") == 1 and r.get("validation_rounds") == 2]
    assert (claims["`make demo`"].k, claims["`make demo`"].n) == (sum(r["k"] for r in runs), 200 * len(runs))
    assert len(runs) >= 8 and claims["`make demo`"].source == "benchmarks/results/demo_preset.json"
    h = read_json(BENCH / "learn_3mm.json")["later_protocols"]["H_rate_limited_learner"]
    first: dict[int, int] = {}
    for s in h["seeds_first"] + h["seeds_after"]:
        first.setdefault(s["seed"], s["k"])
    trained = claims["DDPGfD at ±3 mm (x, y)"]
    assert sorted(first) == [0, 1, 2, 3, 4] and (trained.k, trained.n) == (sum(first.values()), 2500)
    assert first[1] == 495  # seed 1's first run, not its 500/500 rerun
    assert trained.note == f"worst seed {min(first.values())}/500" and trained.date == h["date"]


def test_the_readmes_python_names_exist() -> None:
    """Every ``shield_data`` name the README shows as Python resolves (a module moved under it fails here)."""
    text = README.read_text()
    dotted = set(re.findall(r"`[^`]*?(shield_data(?:\.\w+)+)", text))
    named = set(re.findall(r"from `(shield_data(?:\.\w+)+)`", text))
    assert len(dotted) >= 6 and named
    for name in dotted:
        mod, obj = name, None
        while mod:
            try:
                found = importlib.import_module(mod)
                break
            except ModuleNotFoundError:
                mod, _, tail = mod.rpartition(".")
                obj = tail if obj is None else f"{tail}.{obj}"
        for part in (obj or "").split("."):
            if part:
                found = getattr(found, part)
    for mod in named:  # "`collect(...)` from `shield_data.sim_collect.collector`": the call's name is there
        before = text.split(f"from `{mod}`")[0].rsplit("`", 2)[-2]
        call = re.match(r"\W*(\w+)", before).group(1)
        assert hasattr(importlib.import_module(mod), call), (call, mod)


def test_the_readmes_bibtex_parses_as_one_entry() -> None:
    bib = re.search(r"```bibtex\n(.*?)```", README.read_text(), flags=re.S).group(1)
    assert bib.count("@inproceedings{") == 1 and bib.count("{") == bib.count("}")
    assert "Luo, Jianlan" in bib and "Robotics: Science and Systems" in bib and "2021" in bib


# ------------------------------------------------------------------------------------------- the claims
def _bench(tmp_path):
    """A README directory with copies of the committed results, a file of its own claims, an unknown kind
    and a sub-directory of units (as a running experiment leaves them)."""
    bench = tmp_path / "benchmarks" / "results"
    bench.mkdir(parents=True)
    for name in ("demo_preset.json", "learn_3mm.json"):
        shutil.copy(BENCH / name, bench / name)
    (bench / "mine.json").write_text(json.dumps({"claims": [
        {"setting": "my rig: USB", "k": 9, "n": 10, "time": "3 min", "hardware": "a laptop", "date": "2027-01-02",
         "ignored": 1}]}))
    (bench / "other.json").write_text(json.dumps({"what": "a kind with no reader", "runs": [{"k": 1, "n": 2}]}))
    (bench / "learn_cell").mkdir()
    (bench / "learn_cell" / "unit.json").write_text(json.dumps({"unit": "x", "policy": {"k": 0, "n": 500}}))
    return bench


def test_known_kinds_their_own_claims_and_nothing_else(tmp_path) -> None:
    bench = _bench(tmp_path)
    claims = read_claims(bench, tmp_path)
    assert [c.source for c in claims] == ["benchmarks/results/demo_preset.json"] * 2 + \
        ["benchmarks/results/learn_3mm.json"] * 2 + ["benchmarks/results/mine.json"]
    mine = claims[-1]
    assert (mine.setting, mine.k, mine.n, mine.time, mine.hardware, mine.date) == (
        "my rig: USB", 9, 10, "3 min", "a laptop", "2027-01-02")
    table = render_blocks(tmp_path, tmp_path / "results")["results"]
    assert "| my rig: USB | 9/10, 90.0% [59.6, 98.2] | 3 min | a laptop | 2027-01-02 | [mine.json]" in table
    assert "other" not in table and "learn_cell" not in table and "0/500" not in table
    assert "plunge" in table and "No results yet" not in table


def test_a_known_file_of_another_shape_names_itself(tmp_path) -> None:
    bench = _bench(tmp_path)
    (bench / "learn_3mm.json").write_text(json.dumps({"experiment": "x"}))
    with pytest.raises(ClaimError, match="learn_3mm.json.*learn_3mm_claims"):
        read_claims(bench, tmp_path)


# ------------------------------------------------------------------------------------------- the blocks
def test_blocks_round_trip(tmp_path) -> None:
    _bench(tmp_path)
    readme = tmp_path / "README.md"
    begin, end = markers("demo")
    readme.write_text(f"# x\n\nbefore\n{begin}\nold demo\n{end}\n{README_BEGIN}\nold\n{README_END}\nafter\n")
    assert update_readme(readme, tmp_path / "results") is True
    text = readme.read_text()
    blocks = render_blocks(tmp_path, tmp_path / "results")
    assert readme_section(text) == blocks["results"].strip() and readme_section(text, "demo") == blocks["demo"]
    assert "old" not in text and text.startswith("# x\n\nbefore\n") and text.endswith("after\n")
    assert "held-out successes after about" in blocks["demo"] and "demo_preset.json" in blocks["demo"]
    assert update_readme(readme, tmp_path / "results") is False  # unchanged content: not rewritten
    readme.write_text(f"only the results\n{README_BEGIN}\n{README_END}\n")
    assert update_readme(readme, tmp_path / "results") and readme_section(readme.read_text()) == \
        blocks["results"].strip()  # the demo block is optional
    for bad in ("no markers\n", f"{README_END}\n{README_BEGIN}\n", f"{README_BEGIN}\n{README_BEGIN}\n{README_END}\n",
                f"{README_BEGIN}\n{README_END}\n{begin}\n"):
        readme.write_text(bad)
        with pytest.raises(ConfigError, match="begin"):
            update_readme(readme, tmp_path / "results")


def test_readme_only_rewrites_nothing_but_the_blocks(tmp_path, capsys) -> None:
    """``reproduce --readme-only`` needs no preset; on copies of the repository's README and results it
    changes nothing (they are generated already), and it fills a stale block back in."""
    shutil.copytree(BENCH, tmp_path / "benchmarks" / "results", ignore=shutil.ignore_patterns("learn_cell"))
    shutil.copytree(REPO / "results", tmp_path / "results")
    shutil.copy(README, tmp_path / "README.md")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    argv = ["reproduce", "--readme-only", "--readme", str(tmp_path / "README.md"), "--out", str(tmp_path / "results")]
    assert main(argv) == 0
    assert f"readme: {tmp_path / 'README.md'}" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    text = README.read_text()
    stale = text.replace(readme_section(text), "stale")
    (tmp_path / "README.md").write_text(stale)
    assert main(argv) == 0
    assert (tmp_path / "README.md").read_text() == text


def test_the_readmes_results_block_parses_as_a_table() -> None:
    rows = [ln for ln in readme_section(README.read_text()).splitlines() if ln.startswith("|")]
    assert len(rows) >= 5 and {ln.count(" | ") for ln in rows[2:]} == {5} and rows[1] == "|---" * 6 + "|"
