"""The command line as people type it: the configuration positionally, ``calib`` alone, and
an example at the end of every ``--help`` (issue 22 item 5)."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from calib.cli import COMMANDS, EXAMPLES, FIRST_STEPS, build_parser, main

ROOT = Path(__file__).resolve().parent.parent


def _commands() -> dict:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices


def _parses(line: str) -> None:
    words = shlex.split(line, comments=True)
    assert words[0] == "calib", line
    build_parser().parse_args(words[1:])  # SystemExit (argparse's error) fails the test


def test_calib_alone_shows_the_first_commands_and_succeeds(capsys) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert out == FIRST_STEPS
    assert "calib session" in out and "calib report" in out and "calib cell" in out
    firsts = [line.split("   ")[0].strip() for line in out.splitlines()
              if line.startswith("  calib ")]
    assert len(firsts) >= 4
    for line in firsts:  # every command shown is one the parser takes
        _parses(line.replace("<session folder>", "sim-20261219-120000"))


def test_every_command_help_ends_with_an_example_that_parses(capsys) -> None:
    commands = _commands()
    assert set(COMMANDS) <= set(commands)
    for name in commands:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        out = capsys.readouterr().out.rstrip().splitlines()
        assert out[-2] == "Example:", f"`calib {name} --help` does not end with an example"
        example = out[-1].strip()
        assert example.startswith(f"calib {name}"), example
        _parses(example)
    assert set(EXAMPLES) >= set(commands), "a command without an entry in calib.cli.EXAMPLES"
    from calib.cli import EXAMPLE_NEEDS
    from tests.docexamples import REASONS

    assert set(EXAMPLE_NEEDS.values()) <= set(REASONS)


def _captured_session(monkeypatch) -> list:
    import calib.session

    seen: list = []

    class Done:
        calibration_path = "x"

        class solution:  # noqa: N801 - stands in for a Solution
            failed = False

    def fake_run_session(cfg, **kw):
        seen.append((cfg, kw))
        return Done

    monkeypatch.setattr(calib.session, "run_session", fake_run_session)
    return seen


@pytest.mark.parametrize("form", ["positional", "option", "both"])
def test_a_session_takes_its_configuration_positionally_or_with_config(monkeypatch, form):
    seen = _captured_session(monkeypatch)
    cfg = str(ROOT / "configs" / "sim.toml")
    argv = {"positional": [cfg], "option": ["--config", cfg], "both": [cfg, "--config", cfg]}
    assert main(["session", *argv[form], "-q"]) == 0
    (loaded, kw), = seen
    assert loaded.path == Path(cfg).resolve() and kw["resume"] is None


def test_two_different_configurations_are_refused(monkeypatch, capsys) -> None:
    _captured_session(monkeypatch)
    a, b = ROOT / "configs" / "sim.toml", ROOT / "configs" / "camera_on_stage.toml"
    assert main(["session", str(a), "--config", str(b)]) == 2
    assert f"two configurations given ({a} and --config {b}): give one" in \
        capsys.readouterr().err


def test_a_session_folder_given_as_the_configuration_says_how_to_resume(tmp_path, capsys):
    folder = tmp_path / "sim-20261219-120000"
    folder.mkdir()
    (folder / "config.toml").write_text("")
    assert main(["session", str(folder)]) == 2
    err = capsys.readouterr().err
    assert f"`calib session --resume {folder}`" in err
    assert f"`calib session {folder / 'config.toml'}`" in err


def test_the_cell_dry_run_takes_its_configuration_positionally(capsys) -> None:
    cfg = str(ROOT / "configs" / "pnp_sim.toml")
    assert main(["cell", cfg, "--dry-run"]) == 0
    positional = capsys.readouterr().out
    assert main(["cell", "--config", cfg, "--dry-run"]) == 0
    assert capsys.readouterr().out == positional and positional


def test_each_command_names_the_other_when_given_the_other_kind_of_configuration(capsys):
    session_cfg, cell_cfg = ROOT / "configs" / "sim.toml", ROOT / "configs" / "pnp_sim.toml"
    assert main(["cell", str(session_cfg), "--dry-run"]) == 2
    assert f"use `calib session {session_cfg}`" in capsys.readouterr().err
    assert main(["session", str(cell_cfg)]) == 2
    assert f"use `calib cell {cell_cfg}`" in capsys.readouterr().err


def test_recalibrate_takes_the_configuration_after_the_folder(monkeypatch, tmp_path) -> None:
    import calib.recalibrate

    seen: list = []

    def fake(folder, cfg, **kw):
        seen.append((folder, cfg))
        raise calib.recalibrate.ConfigError("stop here")

    monkeypatch.setattr(calib.recalibrate, "recalibrate", fake)
    cfg = str(ROOT / "configs" / "sim.toml")
    assert main(["recalibrate", "sample_data", cfg]) == 2
    assert seen[0][0] == "sample_data" and seen[0][1].path == Path(cfg).resolve()


@pytest.mark.parametrize("argv, calibration, config", [
    (["runs/a"], "runs/a", None),
    (["runs/a/calibration.json", "my.toml"], "runs/a/calibration.json", "my.toml"),
    (["my.toml", "runs/a"], "runs/a", "my.toml"),
    (["--calibration", "runs/a", "my.toml"], "runs/a", "my.toml"),
])
def test_check_sorts_its_files_into_calibration_and_configuration(argv, calibration, config):
    from calib.cli.check import _positional_files

    args = build_parser().parse_args(["check", *argv])
    _positional_files(args)
    assert (args.calibration, args.config) == (calibration, config)


def test_check_without_a_calibration_asks_for_one(capsys) -> None:
    assert main(["check", "--points", "2"]) == 2
    assert "which calibration?" in capsys.readouterr().err
