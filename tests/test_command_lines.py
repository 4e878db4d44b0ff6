"""The command lines fail fast and read plainly (issue 46, item 3).

Every path, count and range is checked by argparse before the first episode: a one-line
usage error naming the option, exit status 2, no traceback. Help text has no reST, one
example per line, each default once, required options without a default.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import dbb_gym
from dbb_gym._arguments import available_cores, description, plain_text
from dbb_gym.cli import build_parser
from dbb_gym.cli import main as cli_main
from dbb_gym.main_job import Args
from dbb_gym.training import parse_args

ROOT = Path(__file__).resolve().parents[1]


def usage_error(capsys: pytest.CaptureFixture[str], run, option: str) -> str:  # noqa: ANN001
    with pytest.raises(SystemExit) as exit_:
        run()
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    assert "Traceback" not in err
    assert f"argument {option}" in err, err
    return err


@pytest.mark.parametrize("argv, option", [
    (["--models", "/tmp/does/not/exist.zip"], "--models"),
    (["--models", "agents/models"], "--models"),  # a folder, not a model
    (["--marl-models", "/nowhere/actor.pt2"], "--marl-models"),
    (["--rllib-models", "/nowhere/checkpoint"], "--rllib-models"),
    (["--runs", "/nowhere/run"], "--runs"),
    (["--models-dir", "/nowhere"], "--models-dir"),
    (["--from-results", "/nowhere/results.json"], "--from-results"),
    (["--jobs", "-1"], "--jobs"),
    (["--jobs", "two"], "--jobs"),
    (["--num-random", "-3"], "--num-random"),
    (["--episodes", "0"], "--episodes"),
    (["--difficulty", "2"], "--difficulty"),
    (["--difficulty", "-0.1"], "--difficulty"),
    (["--max-seconds", "-5"], "--max-seconds"),
    (["--horizon", "nan"], "--horizon"),
])
def test_the_main_job_refuses_a_bad_argument_before_any_episode(capsys, argv, option):
    err = usage_error(capsys, lambda: parse_args(Args, argv, prog="dbb-gym evaluate"), option)
    assert err.count("\n") <= 30  # usage + one error line


def test_the_main_job_checks_a_model_path_without_doubling_its_extension(tmp_path, capsys):
    model = tmp_path / "model.zip"
    model.write_bytes(b"PK")
    assert parse_args(Args, ["--models", str(model)]).models == [str(model)]
    # SB3 appends .zip itself: the name without it is taken when the file exists
    assert parse_args(Args, ["--models", str(tmp_path / "model")]).models == [
        str(tmp_path / "model")]
    err = usage_error(capsys, lambda: parse_args(Args, ["--models", str(tmp_path / "x.zip")]),
                      "--models")
    assert ".zip.zip" not in err


def test_jobs_zero_means_every_available_core():
    assert parse_args(Args, ["--jobs", "0"]).jobs == available_cores() >= 1
    assert parse_args(Args, ["--jobs", "3"]).jobs == 3


@pytest.mark.parametrize("argv, option", [
    (["decentralised", "--from-results", "/nowhere.json"], "--from-results"),
    (["decentralised", "--models", "/nowhere.zip"], "--models"),
    (["deadlocks", "--jobs", "-1"], "--jobs"),
    (["falsify", "--model", "/nowhere.zip"], "--model"),
    (["falsify", "--replay", "/nowhere/case.json"], "--replay"),
    (["falsify", "--table", "/nowhere"], "--table"),
    (["gif", "--scenario", "statc"], "--scenario"),
    (["warmup", "--jobs", "-2"], "--jobs"),
])
def test_dbb_gym_refuses_a_bad_argument_in_one_line(capsys, argv, option):
    usage_error(capsys, lambda: cli_main(argv), option)


def test_evaluate_through_dbb_gym_refuses_before_running(capsys):
    usage_error(capsys, lambda: cli_main(["evaluate", "--models", "/tmp/no/such.zip"]),
                "--models")


@pytest.mark.parametrize("script, argv, option", [
    ("agents/evaluate.py", ["--models", "/tmp/does/not/exist.zip", "--num-random", "4",
                            "--no-presets", "--no-shipped"], "--models"),
    ("agents/train.py", ["--difficulty", "3"], "--difficulty"),
    ("agents/train.py", ["--scenario", "statc"], "--scenario"),
    ("agents/train_marl.py", ["--num-tasks", "0"], "--num-tasks"),
    ("agents/safety_table.py", ["--runs", "/nowhere"], "--runs"),
])
def test_the_scripts_refuse_a_bad_argument_at_once(script, argv, option):
    done = subprocess.run([sys.executable, str(ROOT / script), *argv], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert f"argument {option}" in done.stderr


def help_of(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit):
        cli_main([*argv, "--help"])
    return capsys.readouterr().out


def test_help_text_is_plain_with_one_default_each(capsys):
    texts = {"dbb-gym": help_of([], capsys)}
    for command in build_parser()._subparsers._group_actions[0].choices:  # type: ignore[union-attr]
        texts[command] = help_of([command], capsys)
    for name, text in texts.items():
        assert "``" not in text and not re.search(r":[a-z]+:`", text), name
        assert "(default: )" not in text and "(default: None)" not in text, name
        assert not re.search(r"\(default: [^)]*\)\s*\(default:", text), name
    # the examples of the main job, one per line
    examples = [line for line in texts["evaluate"].splitlines()
                if line.strip().startswith("dbb-gym evaluate --")]
    assert len(examples) >= 3
    # a required option shows no default
    out = re.search(r"--out OUT\s+(.*)", texts["reproduce"])
    assert out is not None and "default" not in out.group(1)


def test_plain_text_and_descriptions():
    assert plain_text("``identify`` of :mod:`dbb_gym.main_job` and :class:`~a.b.Shield`") == \
        "identify of dbb_gym.main_job and Shield"
    text = description("A long\nparagraph.\n\n    cmd --one\n    cmd --two\n")
    assert text == "A long paragraph.\n\n    cmd --one\n    cmd --two"


def test_every_scenario_error_lists_every_allowed_name():
    with pytest.raises(ValueError, match="'random'") as err:
        gym.make(dbb_gym.ENV_ID, scenario="statc")
    assert all(name in str(err.value) for name in ("static", "dynamic", "realistic"))
