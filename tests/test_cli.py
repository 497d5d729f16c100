"""The ``calib`` command line as an operator meets it: version, help texts, the API's names."""

from __future__ import annotations

import pytest

import calib
from calib.cli import main


def test_calib_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"calib {calib.__version__}"


def test_help_texts_show_a_percent_sign_once(capsys):
    from calib.cli import COMMANDS

    for command in COMMANDS:
        with pytest.raises(SystemExit):
            main([command, "--help"])
        out = capsys.readouterr().out
        assert "%%" not in out, command
        if command == "target":
            assert "100 % scale" in " ".join(out.split())


def test_dir_of_the_package_is_its_public_api():
    names = dir(calib)
    for helper in ("Any", "annotations", "importlib", "_LAZY"):
        assert helper not in names
    assert set(calib.__all__) <= set(names) and "__version__" in names
    for name in calib.__all__:  # every listed name resolves
        assert getattr(calib, name) is not None
