"""Model cards: train writes one into the run; it reports the run's own files and its evaluation."""

from __future__ import annotations

import json
import shutil

import pytest

from shield_data.errors import PolicyError
from shield_data.training.model_card import model_card_fields, render_model_card, write_model_card
from shield_data.training.run_dir import is_run_dir


def test_train_writes_a_model_card(train_run) -> None:
    text = (train_run.dir / "README.md").read_text()
    cfg = json.loads((train_run.dir / "config.json").read_text())
    assert text.startswith("---\nlicense: apache-2.0") and "# DDPGfD policy: nist-usb (perturbation)" in text
    assert f"| online episodes | {train_run.summary['online_episodes']} (" in text
    assert f"| learner updates | {cfg['learner_steps']} |" in text
    assert "| modality | pose-ft |" in text and "force_z" in text  # the actor's inputs, by name
    assert "Not evaluated yet" in text


def test_card_verb_adds_the_evaluation_found_in_the_run(train_run, tmp_path, capsys) -> None:
    from shield_data.cli import main

    run = tmp_path / "run"
    shutil.copytree(train_run.dir, run)
    assert main(["eval", "--policy", str(run), "--episodes", "2", "--out", str(run / "RESULTS.json")]) == 0
    res = json.loads((run / "RESULTS.json").read_text())
    assert main(["card", str(run)]) == 0
    assert "model card:" in capsys.readouterr().out
    text = (run / "README.md").read_text()
    assert f"| {res['successes']}/2 | {100 * res['success_rate']:.1f}% |" in text
    assert "Not evaluated yet" not in text
    # given results win over found ones
    fields = model_card_fields(run, [{**res, "policy": "given", "condition": "rot45"}])
    assert "| given | nist-usb | rot45 |" in fields["evaluation"]


def test_not_a_run_dir(tmp_path) -> None:
    assert not is_run_dir(tmp_path)
    with pytest.raises(PolicyError, match="not a training run directory"):
        render_model_card(tmp_path)
    with pytest.raises(PolicyError):
        write_model_card(tmp_path)
