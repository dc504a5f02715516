"""The CLI derived from the configs: every documented command line parses, docs/cli.md's verbs are --help's,
options have one default, nested configs are settable, outputs are refused first; the progress renderer."""

from __future__ import annotations

import dataclasses
import io
import pathlib
import re
import shlex
import subprocess
import sys

import pytest

from shield_data.cli import VERBS, main, parse_args
from shield_data.demo import DemoConfig
from shield_data.progress import (
    Note,
    StageAdvanced,
    StageFinished,
    StageStarted,
    StopReason,
    TrainFinished,
    TrainProgress,
    tracked,
)
from shield_data.progress_render import ProgressRenderer

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "acceptance"


# ------------------------------------------------------------------------------- documented command lines
def _code_blocks(text: str) -> list[str]:
    return re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S)


def _documented() -> list[tuple[str, str]]:
    """(where, command line after ``shield-data``) for every invocation in README, docs, examples, Makefile."""
    found: list[tuple[str, str]] = []
    for md in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for block in _code_blocks(md.read_text()):
            for line in block.splitlines():
                if line.strip().startswith("shield-data "):
                    found.append((md.name, line.strip()[len("shield-data "):]))
    for ex in sorted((REPO / "examples").glob("*")):
        for m in re.finditer(r"#.*?shield-data (.+)$", ex.read_text(), flags=re.M):
            found.append((ex.name, m.group(1)))
    mk = (REPO / "Makefile").read_text()
    assert "shield-data demo $(if $(OUT),--out $(OUT))" in mk
    found += [("Makefile", "demo"), ("Makefile", "demo --out OUT")]
    slice_sh = SHARED / "slice.sh"
    if slice_sh.is_file():
        for m in re.finditer(r'"\$SD" (.+?)(?: \|\||&&|$)', slice_sh.read_text(), flags=re.M):
            line = re.sub(r'"\$\(find [^)]*\)"', "x.mcap", m.group(1)).replace("$tmp", "/tmp/t")
            found.append(("slice.sh", line))
    return found


def _argv(line: str) -> tuple[list[str], bool]:
    """A documented line as argv (placeholders filled), and whether it is complete (no ``...``)."""
    line = line.split("  #", 1)[0].strip()
    line = line.replace("--repo-id ...", "--repo-id local/x").replace("--root ...", "--root ROOT")
    complete = "..." not in line
    line = line.replace("...", "").replace("[", "").replace("]", "")
    argv = []
    for tok in shlex.split(line):
        tok = tok.split("|")[0]  # the first of 'scripted|spiral|RUN_DIR'
        argv.append("1" if tok in ("N", "S", "I") else tok)
    return argv, complete


DOCUMENTED = _documented()


def test_the_documentation_has_command_lines() -> None:
    verbs = {_argv(line)[0][0] for _, line in DOCUMENTED}
    assert len(DOCUMENTED) >= 25 and verbs == set(VERBS)


def _help(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("where, line", DOCUMENTED, ids=[f"{w}: {ln[:60]}" for w, ln in DOCUMENTED])
def test_every_documented_command_line_parses(where, line, capsys) -> None:
    argv, complete = _argv(line)
    if complete:
        verb, cfg = parse_args(argv)
        assert verb == argv[0] and isinstance(cfg, VERBS[verb].config())
    else:  # 'collect --task nist-dsub --condition rot45 --camera ...': every flag named is the verb's
        text = _help(capsys, argv[0])
        for flag in (a for a in argv if a.startswith("--")):
            assert re.search(rf"{re.escape(flag)}\b", text), (flag, text)


def test_the_cli_pages_verbs_are_the_help_verbs(capsys) -> None:
    """docs/cli.md's first block: every verb of --help, one line each."""
    page = (REPO / "docs" / "cli.md").read_text()
    section = page.split("## Every verb", 1)[1]
    block = _code_blocks(section)[0]
    documented = [ln.split()[1] for ln in block.splitlines() if ln.startswith("shield-data ")]
    usage = _help(capsys).splitlines()[0]
    listed = set(re.search(r"\{([^}]*)\}", usage).group(1).split(","))
    assert usage.startswith("usage: shield-data") and set(documented) == listed == set(VERBS)
    assert len(documented) == len(set(documented))


def test_readme_flags_as_written(tmp_path) -> None:
    """The README's forms: comma epsilon (and a space form), flags for bools, --no-log-online, choices."""
    _, c = parse_args(["collect", "--task", "nist-usb", "--policy", "spiral", "--episodes", "2", "--out", "l",
                       "--epsilon", "0.003,0.003,0.001,0", "--camera"])
    assert c.epsilon == (0.003, 0.003, 0.001, 0.0) and c.camera is True and c.seed == 0
    _, c2 = parse_args(["collect", "--task", "nist-usb", "--policy", "spiral", "--episodes", "2", "--out", "l",
                        "--epsilon", "0.003", "0.003", "0.001", "-0.1"])
    assert c2.epsilon == (0.003, 0.003, 0.001, -0.1)
    _, t = parse_args(["train", "--dataset", "ds", "--out", "run", "--no-log-online", "--sync", "--camera", "wrist",
                       "--epsilon", "0.003,0.003,0.001,0"])
    assert t.log_online is False and t.camera == "wrist" and t.epsilon == (0.003, 0.003, 0.001, 0.0)
    _, v = parse_args(["convert", "logs", "--repo-id", "local/x", "--root", "ds", "--include-incomplete",
                       "--images", "image", "--align", "average"])
    assert v.include_incomplete and v.images == "image" and v.align == "average"
    with pytest.raises(SystemExit) as exc:
        parse_args(["convert", "logs", "--repo-id", "local/x", "--root", "ds", "--images", "gif"])
    assert exc.value.code == 2


# ------------------------------------------------------------------------------------ one place per option
def test_nested_and_formerly_unreachable_fields_are_settable() -> None:
    _, t = parse_args(["train", "--dataset", "ds", "--out", "run", "--ddpg.gamma", "0.98", "--curriculum.window",
                       "50", "--torch-threads", "2", "--ddpg.hidden", "64", "64", "64"])
    assert t.ddpg.gamma == 0.98 and t.curriculum.window == 50 and t.torch_threads == 2
    assert t.ddpg.hidden == (64, 64, 64)
    _, p = parse_args(["pretrain-vae", "--dataset", "ds", "--camera", "wrist", "--out", "v", "--steps", "600",
                       "--latent", "16"])
    assert p.vae.steps == 600 and p.vae.latent == 16 and p.vae.beta == 4.0


def test_defaults_are_the_dataclasses() -> None:
    from shield_data.training.config import TrainConfig
    from shield_data.training.evaluate import EvalConfig

    assert parse_args(["demo"])[1] == DemoConfig()
    assert parse_args(["eval", "--policy", "spiral"])[1] == EvalConfig(policy="spiral")
    assert parse_args(["train", "--dataset", "d", "--out", "o"])[1] == TrainConfig(dataset="d", out="o")


def test_cli_defines_no_options_by_hand() -> None:
    src = (REPO / "shield_data" / "cli.py").read_text()
    assert "add_argument" not in src and "argparse" not in src


def _flags(cls: type, prefix: str = "") -> list[str]:
    """The option each field of ``cls`` should have (positional fields have none; nested configs recurse)."""
    import typing

    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if "Positional" in str(typ):
            continue
        inner = typing.get_args(typ)[0] if typing.get_origin(typ) is typing.Annotated else typ
        if dataclasses.is_dataclass(inner):
            flat = "name=''" in str(typ) or "name=\'\'" in str(typ)
            out += _flags(inner, prefix if flat else f"{prefix}{f.name}.")
        else:
            out.append("--" + prefix + f.name.replace("_", "-"))
    return out


def test_every_config_field_is_in_its_help(capsys) -> None:
    for verb, spec in VERBS.items():
        text = _help(capsys, verb)
        flags = _flags(spec.config())
        assert flags or verb == "build", verb
        for flag in flags:
            assert re.search(rf"{re.escape(flag)}[\s,]", text), (verb, flag)
    assert "--ddpg.gamma" in _flags(VERBS["train"].config()) and "--steps" in _flags(VERBS["pretrain-vae"].config())


# ------------------------------------------------------------------------------------------ errors first
def _one_line_error(capsys, argv: list, needle: str) -> None:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"shield-data {argv[0]}: error: ") and needle in err[0], err


@pytest.mark.parametrize("argv, needle", [
    (["train", "--dataset", "ds", "--out", "run", "--ddpg.gamma", "2"], "gamma=2.0"),
    (["train", "--dataset", "ds", "--out", "run", "--curriculum.levels", "0"], "curriculum.levels=0"),
    (["train", "--dataset", "ds", "--out", "run", "--task", "no-such-task"], "no-such-task"),
    (["pretrain-vae", "--dataset", "d", "--camera", "wrist", "--out", "o", "--latent", "0"], "'latent': 0"),
    (["view", "x.mcap"], "--save"),
])
def test_config_validation_errors_are_one_line_nested_too(argv, needle, capsys) -> None:
    """``__post_init__`` errors of a verb's config and of its nested configs: ``shield-data VERB: error: ...``."""
    _one_line_error(capsys, argv, needle)


def test_view_refuses_an_existing_save_before_reading(tmp_path, capsys) -> None:
    taken = tmp_path / "taken.rrd"
    taken.write_bytes(b"x")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_text("not an MCAP file")
    _one_line_error(capsys, ["view", garbage, "--save", taken], f"--save='{taken}'")
    assert taken.read_bytes() == b"x"


def test_convert_bag_refuses_an_existing_root_before_reading(tmp_path, capsys) -> None:
    root = tmp_path / "ds"
    root.mkdir()
    _one_line_error(capsys, ["convert", tmp_path / "no.bag", "--topic-map", tmp_path / "no.toml", "--repo-id",
                             "local/x", "--root", root], str(root))


def test_train_refuses_an_existing_out_file_before_reading(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    out.write_text("a file")
    _one_line_error(capsys, ["train", "--dataset", tmp_path / "no-ds", "--out", out], f"out='{out}'")


def test_eval_sweep_refuses_an_existing_plot(tmp_path, capsys) -> None:
    (tmp_path / "R.png").write_bytes(b"png")
    _one_line_error(capsys, ["eval", "--policy", "spiral", "--sweep", "--out", tmp_path / "R.json"], "R.png")


# ----------------------------------------------------------------------------------------------- layering
def test_demo_and_the_renderer_do_not_import_the_cli() -> None:
    code = ("import sys, shield_data.demo, shield_data.progress_render; "
            "assert 'shield_data.cli' not in sys.modules, 'cycle'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    src = (REPO / "shield_data" / "demo.py").read_text()
    assert "shield_data.cli" not in src and 'split("_")' not in src


# ----------------------------------------------------------------------------------------------- renderer
class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _plain() -> tuple[ProgressRenderer, io.StringIO, Clock]:
    out, clock = io.StringIO(), Clock()
    return ProgressRenderer(out, tty=False, interval_s=5.0, clock=clock), out, clock


def test_off_a_terminal_lines_are_rate_bounded() -> None:
    show, out, clock = _plain()
    show(StageStarted("collect", total=100, unit="ep"))
    for i in range(100):  # 100 episodes in 20 s: first, then one per 5 s, then the last
        clock.t += 0.2
        show(StageAdvanced("collect", done=i + 1, total=100))
    show(StageFinished("collect"))
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("collect: 1/100 ep (5.00 ep/s, ETA 0:20)")
    assert lines[-1].startswith("collect: 100/100 ep")
    assert 4 <= len(lines) <= 6, lines


def test_a_stage_that_fails_before_an_item_prints_nothing() -> None:
    show, out, _ = _plain()
    with pytest.raises(RuntimeError), show:
        for _ in tracked(range(3), show, "read logs", 3):
            raise RuntimeError("bad log")
    assert out.getvalue() == ""


def test_tracked_emits_every_item() -> None:
    events = []
    assert list(tracked(iter("abc"), events.append, "eval", 3)) == ["a", "b", "c"]
    assert events == [StageStarted("eval", total=3, unit="ep"), *(StageAdvanced("eval", done=i, total=3)
                                                                  for i in (1, 2, 3)), StageFinished("eval")]


def _train(seed: int, ep: int, t: float) -> TrainProgress:
    return TrainProgress(seed=seed, phase="online", episode=ep, learner_steps=100 * ep, recent_success=0.0,
                         curriculum_level=2, elapsed_s=t, budget_left_s=660 - t, replay=1000, final_episodes=0,
                         level_success=0.4, level_episodes=25)


def test_training_progress_in_a_log_file_per_seed() -> None:
    """What ``make demo > log`` shows while two seeds train: each seed's episodes, the current level's rolling
    success beside the final level's window (0 there until the last level), elapsed time and budget left,
    live (not only at the end)."""
    show, out, clock = _plain()
    show(TrainProgress(seed=0, phase="offline", episode=0, learner_steps=500, elapsed_s=3.0))
    show(Note("seed 1: curriculum: level 1"))
    for ep in range(1, 61):
        clock.t = ep * 1.0
        show(_train(0, ep, clock.t))
        show(_train(1, ep, clock.t))
    live = out.getvalue().splitlines()
    show(TrainFinished(seed=0, stop_reason=StopReason.TIME, online_episodes=60, selected_success=0.9))
    text = out.getvalue()
    assert live[0] == "train seed 0: 0 ep: offline, 500 updates, 0:03 elapsed"
    assert "seed 1: curriculum: level 1" in live
    for s in (0, 1):
        mine = [ln for ln in live if ln.startswith(f"train seed {s}: ")]
        assert 8 <= len(mine) <= 15, mine  # a line per ~5 s over 60 s
    assert ("train seed 0: 30 ep (1.00 ep/s): level 2 success 0.40 (25 ep), final-level success 0.00 (0 ep), "
            "3000 updates, 0:30 elapsed, 10:30 left") in live
    pattern = (r"train seed 1: \d+ ep \([\d.]+ ep/s\): level 2 success 0\.40 \(25 ep\), final-level success "
               r"0\.00 \(0 ep\), \d+00 updates, 0:\d\d elapsed, 10:\d\d left")
    assert any(re.fullmatch(pattern, ln) for ln in live)
    assert text.splitlines()[-1].startswith("train seed 0: 60 ep in 1:00") and "stopped (time)" in text


def test_a_resumed_runs_rate_counts_only_its_new_episodes() -> None:
    """A run resumed at episode 50 shows the rate of this process's episodes, not 50 over a second."""
    show, out, clock = _plain()
    for ep in range(51, 61):
        clock.t = (ep - 50) * 2.0
        show(_train(0, ep, clock.t))
    rates = [float(m) for m in re.findall(r"\(([\d.]+) ep/s\)", out.getvalue())]
    assert rates and all(r == 0.5 for r in rates), out.getvalue()


def test_on_a_terminal_each_stage_is_a_bar() -> None:
    out = io.StringIO()
    show = ProgressRenderer(out, tty=True)
    show(StageStarted("eval spiral", total=4, unit="ep"))
    for i in range(4):
        show(StageAdvanced("eval spiral", done=i + 1, total=4))
    show(_train(3, 7, 12.0))
    show(StageFinished("eval spiral"))
    show.close()
    text = out.getvalue()
    assert "eval spiral" in text and "4/4" in text and "ep/s" in text
    assert "train seed 3" in text and "level 2 success 0.40 (25 ep)" in text and "10:48 left" in text


# ------------------------------------------------------------------------------------------------- smoke
def test_card_verb_prints_dataset_and_model_cards(dataset, train_run, capsys) -> None:
    assert main(["card", str(dataset.root), "--repo-id", dataset.repo_id, "--stdout"]) == 0
    assert dataset.repo_id in capsys.readouterr().out
    assert main(["card", str(train_run.dir), "--stdout"]) == 0
    assert "ddpgfd" in capsys.readouterr().out.lower()
