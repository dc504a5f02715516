"""The embedded default preset end to end on a tiny budget: every artefact it lists exists and reads back."""

from __future__ import annotations

import json

from shield_data.demo import DemoConfig, run_demo


def test_demo_pipeline_on_a_tiny_budget(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    rc = run_demo(DemoConfig(out=out, demos=2, eval_episodes=2, online_minutes=0.3, offline_steps=10,
                             train_seeds=1, validation_episodes=2))
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "ddpgfd (trained)" in printed and "scripted" in printed and "spiral" in printed
    run = out / "run" / "seed_0"
    for p in (out / "demo_logs", out / "dataset" / "meta" / "info.json", run / "actor.safetensors",
              out / "demo_episode.rrd", out / "last_online_episode.rrd", out / "summary.json"):
        assert p.exists(), p
    results = {name: json.loads((out / f"results_{name}.json").read_text()) for name in ("ddpgfd", "scripted", "spiral")}
    assert all(r["episodes"] == 2 for r in results.values())
    card = (run / "README.md").read_text()  # the model card carries the trained policy's evaluation
    k = results["ddpgfd"]["successes"]
    assert f"| ddpgfd (trained) | nist-usb | perturbation | {k}/2 |" in card
    assert json.loads((run / "config.json").read_text())["ddpg"]["hidden"] == [128, 128]  # the preset's learner
    summary = json.loads((out / "summary.json").read_text())
    assert [r["policy"] for r in summary["results"]][1:] == ["scripted", "spiral"]
    # off a terminal (as in `make demo > log`) the training phase still shows each seed's progress in lines
    train_lines = [ln for ln in captured.err.splitlines() if ln.startswith("train seed 0: ")]
    assert train_lines and "stopped (" in train_lines[-1], captured.err
    assert any("elapsed" in ln for ln in train_lines[:-1]), captured.err
    assert summary["train"]["seed"] == 0 and "selected seed 0" in captured.err
    # a budget this small ends before any actor passes validation: said, beside the shipped actor's figure
    assert summary["train"]["stop"] != "target"
    assert "the budget ended before an actor passed validation; shipped: " in captured.err
    assert "NOTE: the trained policy did not pass validation before its budget ended" in printed
    assert f"held out here: {k}/2" in printed
