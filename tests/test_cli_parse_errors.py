"""A command line the parser refuses is one line on stderr, naming the option, the value and what it takes,
and exit status 2 (issue 22): not tyro's multi-line box."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest
import tyro

from shield_data.cli import _refusal, main

DONE = ["x", "--repo-id", "local/x", "--root", "ds"]  # convert's required arguments (parsing reads no files)


def _refused(capsys, argv: list[str]) -> str:
    """``shield-data ARGV``'s one stderr line; it must exit 2 and print nothing on stdout."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert exc.value.code == 2 and out == "" and len(lines) == 1, (exc.value.code, out, err)
    assert "╭" not in lines[0] and "│" not in lines[0]
    return lines[0]


@pytest.mark.parametrize("argv, names", [
    # a value the option's type cannot read, with the verb's required arguments missing (reported first) or given
    (["convert", "--fps", "abc"], ["--fps: 'abc' is not a float"]),
    (["convert", *DONE, "--fps", "abc"], ["--fps: 'abc' is not a float"]),
    (["convert", "--staleness-s", "abc"], ["--staleness-s: 'abc' is not a float"]),
    (["convert", *DONE, "--staleness-s", "abc"], ["--staleness-s: 'abc' is not a float"]),
    (["train", "--offline-steps", "abc"], ["--offline-steps: 'abc' is not an int"]),
    (["view", "--episode", "x"], ["--episode: 'x' is not an int"]),
    (["view", "log.mcap", "--episode", "x"], ["--episode: 'x' is not an int"]),
    (["collect", "--task", "nist-usb", "--policy", "spiral", "--episodes", "1.5", "--out", "l"],
     ["--episodes: '1.5' is not an int"]),
    (["train", "--ddpg.gamma", "x"], ["--ddpg.gamma: 'x' is not a float"]),  # a nested config's option
    (["train", "--ddpg.hidden", "64", "x"], ["--ddpg.hidden: '64 x' is not a list of ints"]),
    # a bad choice of a Literal, on two verbs
    (["convert", "--images", "bogus"], ["--images: 'bogus' is not one of: video, image"]),
    (["collect", "--task", "nist-usb", "--policy", "spiral", "--episodes", "1", "--out", "l", "--executor", "nope"],
     ["--executor: 'nope' is not one of: local, ray"]),
    (["convert", *DONE, "--align", "bad"], ["--align: 'bad' is not one of: hold, nearest, average, None"]),
    # unknown options, missing required arguments, a missing value
    (["eval", "--policy", "spiral", "--alignx", "3"], ["unrecognized arguments: --alignx 3"]),
    (["convert", *DONE, "--bogus"], ["unrecognized arguments: --bogus"]),
    (["collect", "--task", "nist-usb"], ["missing --policy, --episodes, --out"]),
    (["view"], ["missing LOG.mcap|DATASET_DIR|BAG"]),
    (["convert", "x", "--bogus", "1"], ["missing --repo-id, --root", "unrecognized arguments: --bogus 1"]),
    (["convert", *DONE, "--fps"], ["--fps: no value given (expected a float"]),
    # --epsilon's own reader
    (["collect", "--task", "nist-usb", "--policy", "spiral", "--episodes", "1", "--out", "l", "--epsilon", "1,2"],
     ["--epsilon '1,2': expected 4 numbers"]),
])
def test_a_refused_command_line_is_one_line(argv, names, capsys) -> None:
    line = _refused(capsys, argv)
    assert line.startswith(f"shield-data {argv[0]}: error: "), line
    for name in names:
        assert name in line, line


def test_a_bad_or_missing_verb_is_one_line(capsys) -> None:
    line = _refused(capsys, ["nosuchverb"])
    assert line.startswith("shield-data: error: unknown command 'nosuchverb'; expected one of: collect, ")
    assert "reproduce" in line
    assert _refused(capsys, []).startswith("shield-data: error: missing command; expected one of: collect, ")
    assert "unrecognized arguments: --fps" in _refused(capsys, ["--fps", "3"])


def test_the_console_script_exits_2_with_one_line() -> None:
    exe = pathlib.Path(sys.executable).parent / "shield-data"
    proc = subprocess.run([str(exe), "convert", "--fps", "abc"], capture_output=True, text=True, timeout=120,
                          check=False, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["shield-data convert: error: --fps: 'abc' is not a float or None"]


@pytest.mark.parametrize("argv", [["convert"], ["convert", "--fps", "abc"], []])
def test_help_still_wins(argv, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    out, err = capsys.readouterr()
    assert exc.value.code == 0 and err == ""
    assert out.startswith(f"usage: shield-data {argv[0] if argv else ''}".rstrip()) and "--help" in out


def test_a_tyro_without_the_hook_still_gives_one_line(monkeypatch, capsys) -> None:
    """tyro's parse-error hook is private: without it, its box is flattened to the line (option and value kept)."""
    monkeypatch.delattr(tyro._errors, "on_parse_error")
    line = _refused(capsys, ["convert", "--images", "bogus"])
    assert line.startswith("shield-data convert: error: ") and "'bogus'" in line and "--images" in line
    line = _refused(capsys, ["train", "--offline-steps", "abc"])
    assert "--offline-steps" in line and "'abc' is not an int" in line


def test_a_failure_this_cli_does_not_produce_is_tyros_words_on_one_line() -> None:
    event = tyro._errors.MutexConflict(prog="shield-data x", first=None, second=None, first_token="--a",
                                       second_token="--b")
    line = _refusal(event)
    assert "\n" not in line and "--a" in line and "--b" in line and "not allowed together" in line
