"""Every command and code block of README.md and docs/ runs (issue 22 item 4): a documented
example that breaks fails here. The convention is in tests/docexamples.py."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.cellkit import cell_text
from tests.docexamples import (
    COMMAND_LANGS,
    PYTHON_LANGS,
    REASONS,
    ROOT,
    TEXT_LANGS,
    TOML_LANGS,
    Block,
    Command,
    blocks,
    doc_files,
    recordings_named,
    words,
)

#: The two commands at the top of README.md start with what .ci/run does first.
INSTALL = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && "

#: Most examples a page may leave unrun (each marked with its reason).
MAX_NOT_RUN = 8


def fast_session_text() -> str:
    """configs/sim.toml (its lens, the whole field of view) 100x faster, on a 5x5 grid with
    2 frames per point: still a lens calibration, in a quarter of the time."""
    text = (ROOT / "configs" / "sim.toml").read_text(encoding="utf-8")
    for pattern, new in ((r"^time_scale = .*$", "time_scale = 0.01"), (r"^nx = \d+", "nx = 5"),
                         (r"^ny = \d+", "ny = 5"),
                         (r"^frames_per_point = \d+", "frames_per_point = 2")):
        text, n = re.subn(pattern, new, text, count=1, flags=re.M)
        assert n == 1, pattern
    return text


@pytest.fixture(scope="session")
def examples_home(tmp_path_factory) -> Path:
    """configs/ (the simulated cells made faster; the others as they are) and sample_data/."""
    home = tmp_path_factory.mktemp("docs-home")
    shutil.copytree(ROOT / "configs", home / "configs")
    (home / "configs" / "sim.toml").write_text(fast_session_text(), encoding="utf-8")
    (home / "configs" / "pnp_sim.toml").write_text(cell_text(), encoding="utf-8")
    return home


def _as_the_shell_would(args: list[str]) -> list[str]:
    """``~`` expanded, and a pattern replaced by the files it matches (sorted)."""
    import glob

    out: list[str] = []
    for a in args:
        a = os.path.expanduser(a)
        matches = sorted(glob.glob(a)) if any(ch in a for ch in "*?[") else []
        out += matches or [a]
    return out


class Reader:
    """Runs a page's blocks in order in one working folder, as a reader would."""

    def __init__(self, home: Path, work: Path, monkeypatch, capsys) -> None:
        import calib.config
        import calib.pnp.config

        self.home, self.work, self.capsys = home, work, capsys
        (work / "configs").symlink_to(home / "configs")
        (work / "sample_data").symlink_to(ROOT / "sample_data")
        monkeypatch.chdir(work)
        home_dir = work / "home"  # ~: a user with an OpenPnP installation
        (home_dir / ".openpnp2").mkdir(parents=True)
        shutil.copy(ROOT / "tests" / "data" / "openpnp" / "machine.xml",
                    home_dir / ".openpnp2" / "machine.xml")
        monkeypatch.setenv("HOME", str(home_dir))
        monkeypatch.setattr(calib.config, "default_config_path",
                            lambda: home / "configs" / "sim.toml")
        monkeypatch.setattr(calib.pnp.config, "default_pnp_config_path",
                            lambda: home / "configs" / "pnp_sim.toml")
        path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
        self.env = {**os.environ, "HOME": str(home_dir), "PATH": path, "COLUMNS": "120"}

    # ---------------------------------------------------------------- recordings
    def _recording(self, cell: str) -> Path:
        runs = self.work / "runs"
        made = sorted((p for p in runs.glob(f"{cell}-*") if p.is_dir() and not p.is_symlink()),
                      key=lambda p: p.stat().st_mtime) if runs.is_dir() else []
        if made:
            return made[-1]
        ref = self.home / "recordings" / cell
        if not ref.is_dir():
            from calib.cli import main

            command = {"sim": "session", "pnp-sim": "cell"}.get(cell)
            assert command, f"no simulated cell named {cell!r} to record for the examples"
            cfg = self.home / "configs" / ("sim.toml" if command == "session" else "pnp_sim.toml")
            assert main([command, str(cfg), "--out", str(ref), "-q"]) == 0
            self.capsys.readouterr()
        return ref

    def name_recordings(self, text: str) -> None:
        for folder, cell in recordings_named(text):
            path = self.work / folder
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                path.symlink_to(self._recording(cell), target_is_directory=True)

    # ---------------------------------------------------------------- running
    def command(self, b: Block, c: Command) -> None:
        from calib.cli import main

        text = c.text
        where = f"{b.file.relative_to(ROOT)}:{c.line}: `{text}`"
        if text.startswith(INSTALL):  # README's first two commands: CI installs likewise
            ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
            assert "python3 -m venv" in ci and "pip install --quiet -e '.[test]'" in ci, where
            text = text[len(INSTALL):].replace(".venv/bin/", "")
        w = words(text)
        if w[:3] in (["python", "-m", "pytest"], ["python3", "-m", "pytest"]):
            ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
            assert " ".join(w) in ci, f"{where}: .ci/run does not run the test command"
            return
        self.name_recordings(text)
        if w[0] == "calib" and not re.search(r"[|<>;&]|\$\(", text.split("#", 1)[0]):
            rc = main(_as_the_shell_would(w[1:]))
            out = self.capsys.readouterr()
            log = out.out[-3000:] + out.err[-3000:]
        else:
            r = subprocess.run(text, shell=True, cwd=self.work, env=self.env,
                               capture_output=True, text=True, timeout=600)
            rc, log = r.returncode, r.stdout[-3000:] + r.stderr[-3000:]
        assert rc == c.exit, f"{where} exited {rc}, the page expects {c.exit}:\n{log}"

    def python(self, b: Block) -> None:
        self.name_recordings(b.text)
        code = compile(b.text, b.where, "exec")
        exec(code, {"__name__": "__main__"})  # noqa: S102 - the page's own example

    def toml(self, b: Block) -> None:
        from calib.config import parse_config
        from calib.pnp.config import parse_pnp_config

        table = tomllib.loads(b.text)
        if "stage" in table and "slide" in table:
            parse_pnp_config(b.text, path=self.work / "example.toml")
        elif "stage" in table and "mark" in table:
            parse_config(b.text, path=self.work / "example.toml")

    def run(self, b: Block) -> None:
        if b.not_run:
            return
        if b.lang in COMMAND_LANGS:
            for c in b.commands:
                if c.not_run is None:
                    self.command(b, c)
        elif b.lang in PYTHON_LANGS:
            self.python(b)
        elif b.lang in TOML_LANGS:
            self.toml(b)


def _pages() -> list:
    out = []
    for path in doc_files():
        bs = blocks(path)
        if not any(b.lang not in TEXT_LANGS for b in bs):
            continue
        heavy = any(re.search(r"\bcalib (session|cell)\b(?!.*--dry-run)", c.text)
                    for b in bs for c in b.commands) or any(
            recordings_named(b.text) for b in bs)
        out.append(pytest.param(path, id=str(path.relative_to(ROOT)),
                                marks=[pytest.mark.slow] if heavy else []))
    return out


@pytest.mark.parametrize("page", _pages())
def test_the_examples_of_the_page_run(page: Path, examples_home, tmp_path, monkeypatch,
                                      capsys) -> None:
    reader = Reader(examples_home, tmp_path, monkeypatch, capsys)
    for b in blocks(page):
        reader.run(b)


def test_every_block_says_what_it_is_and_text_blocks_hide_no_command() -> None:
    known = (*COMMAND_LANGS, *PYTHON_LANGS, *TOML_LANGS, *TEXT_LANGS)
    for path in doc_files():
        for b in blocks(path):
            assert b.lang in known, f"{b.where}: unknown block language {b.lang!r}"
            if b.lang in TEXT_LANGS:
                assert not re.search(r"(?m)^\$ ", b.text), \
                    f"{b.where}: a `$ ` command in a text block: make it ```console"


def test_examples_that_do_not_run_are_few_and_say_why() -> None:
    unrun = []
    for path in doc_files():
        for b in blocks(path):
            if b.not_run:
                unrun.append((b.where, b.not_run))
            unrun += [(f"{b.file.relative_to(ROOT)}:{c.line}", c.not_run)
                      for c in b.commands if c.not_run]
    bad = [(w, r) for w, r in unrun if r not in REASONS]
    assert not bad, f"not-run:REASON with REASON one of {sorted(REASONS)}: {bad}"
    assert len(unrun) <= MAX_NOT_RUN, f"{len(unrun)} examples do not run: {unrun}"
