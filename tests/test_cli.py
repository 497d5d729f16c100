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


def test_an_unforeseen_io_error_is_an_error_message_not_a_traceback(tmp_path, capsys,
                                                                     monkeypatch):
    import errno
    import os

    import calib.target

    def failing_disk(*a, **kw):
        raise OSError(errno.EIO, os.strerror(errno.EIO), str(tmp_path / "t.png"))

    monkeypatch.setattr(calib.target, "write_target", failing_disk)
    assert main(["target", "--out", str(tmp_path / "t.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("calib target: error: [Errno 5] Input/output error") and \
        "Traceback" not in err


def test_the_session_summary_keeps_the_units_of_x_and_y():
    import io

    import numpy as np
    from rich.console import Console

    from calib.observe import Observation
    from calib.solve import SolveSettings, solve
    from calib.summary import print_summary
    from calib.transform import Transform2D

    truth = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                     scale=0.01, mirrored=True)
    u, v = np.meshgrid(np.linspace(150, 1130, 4), np.linspace(150, 870, 4))
    pix = np.column_stack([u.ravel(), v.ravel()])
    rng = np.random.default_rng(0)
    stage = truth.apply(pix)
    obs = [Observation(i, [], pix[i] + rng.normal(0, 0.02, 2), None, stage[i], stage[i], None,
                       200.0) for i in range(len(pix))]
    sol = solve(obs, SolveSettings(mark_size_mm=2.0), image_size=(1280, 1024))
    buf = io.StringIO()
    print_summary(Console(file=buf, width=200), sol, None, None)
    out = buf.getvalue()
    assert "x [mm]" in out and "y [mm]" in out and "scale [µm/px]" in out
