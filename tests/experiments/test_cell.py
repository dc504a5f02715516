"""One cell step by step, with stand-ins for the verbs: the demonstrations-off cell, the headline cell's
chunks, the 45° transfer of the trained actors."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import pytest
from reproduce_helpers import CELL, cell_result, fake_eval

from shield_data.experiments.aggregate import summary_rows
from shield_data.experiments.cell import _Steps, _train_seed, run_cell
from shield_data.experiments.config import ReproduceConfig, ReproduceError
from shield_data.experiments.matrix import EVAL_SEED, HEADLINE_CHUNK, HEADLINE_SEED, HEADLINE_SOURCE, matrix
from shield_data.experiments.runner import reproduce
from shield_data.experiments.tables import format_rate, render_headline
from shield_data.training.evaluate import wilson_interval


def test_the_demonstrations_off_cell_collects_nothing(tmp_path) -> None:
    """Its seeds run train (``--no-demos``) and eval only: no collect, no convert, no dataset."""
    cell = next(c for c in matrix("standard") if c.name == "ablation-no-demos")
    calls: list = []
    evaluate = fake_eval(calls)

    def cli(argv: list[str]) -> int:
        if argv[0] != "train":
            rc = evaluate(argv)
            path = pathlib.Path(argv[argv.index("--out") + 1])
            path.write_text(json.dumps({**json.loads(path.read_text()), "insertion_time_s": {"mean": 2.0}}))
            return rc
        calls.append(argv)
        run = pathlib.Path(argv[argv.index("--out") + 1])
        run.mkdir(parents=True)
        (run / "train_log.jsonl").write_text(json.dumps({"phase": "online", "episode": 0, "success": False}) + "\n")
        summary = dict.fromkeys(("selected_actor", "stop", "stop_reason"), "x") | dict.fromkeys(
            ("selected_success", "corrections", "correction_steps", "cpu_s", "wall_s", "online_episodes",
             "env_steps"), 0)
        (run / "config.json").write_text(json.dumps({"summary": summary, "train": {}}))
        return 0

    steps = _Steps(cli, cell)
    row = _train_seed(steps, cell, tmp_path, 1, 1)
    assert [a[0] for a in calls] == ["train", "eval"] and "--no-demos" in calls[0] and "--dataset" not in calls[0]
    assert [c["step"] for c in steps.commands] == ["train seed 1", "eval seed 1"]
    assert not (tmp_path / "dataset_1").exists() and row["n"] == cell.eval_episodes



def test_headline_waits_for_its_source_then_runs_chunk_by_chunk(tmp_path) -> None:
    name = f"headline-{HEADLINE_SOURCE}"
    cfg = ReproduceConfig(standard=True, out=tmp_path, cells=(name,), workers=1)
    calls: list = []
    rep = reproduce(cfg, cli=fake_eval(calls))
    assert calls == [] and rep["unfinished"] == [name] and rep["run"] == []
    (tmp_path / "cells").mkdir(exist_ok=True)
    src = cell_result(HEADLINE_SOURCE, next(c for c in matrix("standard") if c.name == HEADLINE_SOURCE).to_json(),
                       499, [None, None, None])
    src["eval"]["policy_id"], src["selected_seed"] = "ddpgfd:run_2", 2
    src["policy_dir"] = f"policies/{HEADLINE_SOURCE}"
    (tmp_path / "cells" / f"{HEADLINE_SOURCE}.json").write_text(json.dumps(src))
    rep = reproduce(cfg, cli=fake_eval(calls))
    assert rep["run"] == [name] and len(calls) == 1  # standard: one chunk of 10,000
    argv = calls[0]
    assert argv[argv.index("--policy") + 1] == str(tmp_path / "policies" / HEADLINE_SOURCE)
    assert argv[argv.index("--seed") + 1] == str(HEADLINE_SEED) and "--workers" in argv

    # more than one chunk; a killed run redoes only its unfinished chunk
    cell = dataclasses.replace(next(c for c in cfg.matrix()), headline_episodes=2 * HEADLINE_CHUNK + 7)
    out2 = tmp_path / "two"
    (out2 / "cells").mkdir(parents=True)
    shutil.copy(tmp_path / "cells" / f"{HEADLINE_SOURCE}.json", out2 / "cells")
    calls.clear()
    res = run_cell(cell, out2, fake_eval(calls), workers=2)
    assert [int(a[a.index("--episodes") + 1]) for a in calls] == [HEADLINE_CHUNK, HEADLINE_CHUNK, 7]
    assert [int(a[a.index("--seed") + 1]) for a in calls] == [HEADLINE_SEED + i for i in range(3)]
    h = res["headline"]
    assert (h["successes"], h["episodes"]) == (2 * HEADLINE_CHUNK + 7 - 3, 2 * HEADLINE_CHUNK + 7)
    assert h["wilson95"] == list(wilson_interval(h["successes"], h["episodes"]))
    assert h["source_selected_seed"] == 2 and h["policy"] == f"policies/{HEADLINE_SOURCE}"
    (out2 / "work" / name / "eval_001.json").unlink()
    calls.clear()
    assert run_cell(cell, out2, fake_eval(calls), workers=2)["headline"] == h
    assert len(calls) == 1 and calls[0][calls[0].index("--seed") + 1] == str(HEADLINE_SEED + 1)

    # the line in tables.md and the row in summary.json
    rows = summary_rows([res])
    assert rows[0]["table"] == "headline" and rows[0]["episodes"] == 2 * HEADLINE_CHUNK + 7
    assert "## Headline cell" in (tmp_path / "tables.md").read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["table"] for r in summary] == ["table1", "headline"] and summary[1]["episodes"] == 10_000
    line = render_headline(rows)
    assert format_rate(h["successes"], h["episodes"], h["wilson95"]) in line and HEADLINE_SOURCE in line



def test_the_45_degree_cell_tests_the_trained_actors_untouched(tmp_path) -> None:
    """A rot45 cell trains nothing: each seed's actor of the perturbation cell, evaluated at the new location
    on the held-out seeds; the seed shipped is the source's (chosen without these episodes)."""
    cells = {c.name: c for c in matrix("standard")}
    cell = cells["nist-usb-pose-ft-rot45"]
    with pytest.raises(ReproduceError, match="nist-usb-pose-ft-perturbation.*not finished"):
        run_cell(cell, tmp_path, fake_eval([]))
    src = cell_result(CELL, cells[CELL].to_json(), 499, [None, None, None])
    src["selected_seed"], src["policy_dir"] = 2, f"policies/{CELL}"
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / f"{CELL}.json").write_text(json.dumps(src))
    with pytest.raises(ReproduceError, match="seed 0 run is missing"):
        run_cell(cell, tmp_path, fake_eval([]))
    for s in (0, 1, 2):
        (tmp_path / "work" / CELL / f"run_{s}").mkdir(parents=True)
        (tmp_path / "work" / CELL / f"run_{s}" / "config.json").write_text("{}")
    calls: list = []
    evaluate = fake_eval(calls)

    def cli(argv: list[str]) -> int:
        if "--sweep" in argv:
            calls.append(argv)
            sweep = {"largest_solved_m": 0.004, "attempts": 10, "max_offset_m": 0.01}
            pathlib.Path(argv[argv.index("--out") + 1]).write_text(json.dumps(sweep))
            return 0
        rc = evaluate(argv)
        path = pathlib.Path(argv[argv.index("--out") + 1])
        path.write_text(json.dumps({**json.loads(path.read_text()), "insertion_time_s": {"mean": 2.0},
                                    "policy": "ddpgfd:x"}))
        return rc

    res = run_cell(cell, tmp_path, cli, workers=1)
    evals = [a for a in calls if "--sweep" not in a]
    assert [a[a.index("--policy") + 1] for a in evals] == [str(tmp_path / "work" / CELL / f"run_{s}") for s in (0, 1, 2)]
    assert all(a[a.index("--condition") + 1] == "rot45" and a[a.index("--seed") + 1] == str(EVAL_SEED) for a in evals)
    assert not [a for a in calls if a[0] == "train"] and not (tmp_path / "policies" / cell.name).exists()
    assert res["selected_seed"] == 2 and res["policy_dir"] == f"policies/{CELL}"
    assert [(r["seed"], r["k"], r["trained_at"]) for r in res["seeds"]] == [(s, 499, "perturbation") for s in (0, 1, 2)]
    assert res["sweep"]["trained"]["largest_solved_m"] == 0.004
    row = summary_rows([res])[0]
    assert (row["condition"], row["trained_at"], row["successes"]) == ("rot45", CELL, 499)
    calls.clear()
    run_cell(cell, tmp_path, cli, workers=1)
    assert calls == []  # finished evals and sweep are not redone
