"""The reference pages under docs/reference/ are generated from the code and kept current
(issue 22 item 3): a changed key, option or schema without the regenerated page fails here."""

from __future__ import annotations

import dataclasses
import json
import re
import typing
from pathlib import Path

from calib.docgen import REFERENCE_DIR, generate, main, stale_pages

ROOT = Path(__file__).resolve().parent.parent


def test_the_generated_reference_pages_are_up_to_date() -> None:
    stale = [str(p.relative_to(ROOT)) for p in stale_pages(ROOT)]
    assert not stale, (f"out of date: {', '.join(stale)}; run `python -m calib.docgen` and "
                       "commit docs/reference/")


def test_the_check_names_a_page_that_drifted(tmp_path, monkeypatch, capsys) -> None:
    import calib.docgen

    pages = generate(ROOT)
    for p, text in pages.items():  # a copy of the pages, one of them edited by hand
        target = tmp_path / p.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text.replace("mm/px", "px/mm") if p.name == "config.md" else text)
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    (tmp_path / "calib").symlink_to(ROOT / "calib")
    monkeypatch.setattr(calib.docgen, "repo_root", lambda: tmp_path)
    assert main(["--check"]) == 1
    assert capsys.readouterr().err.strip() == (
        f"{REFERENCE_DIR / 'config.md'} is out of date: run `python -m calib.docgen`")
    assert main([]) == 0 and main(["--check"]) == 0


def _tree(cls: type, prefix: str = "") -> list[tuple[str, dataclasses.Field]]:
    from calib.config import _unwrap

    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name in ("path", "text", "sha256"):
            continue
        key = f"{prefix}{f.name}"
        out.append((key, f))
        tp = _unwrap(hints[f.name])
        if dataclasses.is_dataclass(tp):
            out += _tree(tp, key + ".")
    return out


def test_every_configuration_key_is_described_and_in_the_reference() -> None:
    from calib.config import Config
    from calib.pnp.config import PnpConfig

    page = (ROOT / REFERENCE_DIR / "config.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"^\| `([a-z0-9_.]+)` \|", page, flags=re.M))
    for cls in (Config, PnpConfig):
        for key, f in _tree(cls):
            assert f.metadata.get("doc", "").strip(), f"{cls.__name__}: `{key}` has no doc"
        leaves = [k for k, f in _tree(cls) if not any(o.startswith(k + ".")
                                                      for o, _ in _tree(cls))]
        missing = [k for k in leaves if k not in documented and k != "actuators"]
        assert not missing, f"{cls.__name__}: not in docs/reference/config.md: {missing}"


def test_every_calibration_file_key_is_described_in_its_schema() -> None:
    for path in (ROOT / "calib" / "schemas").glob("*.schema.json"):
        schema = json.loads(path.read_text(encoding="utf-8"))
        bare = [k for k, v in schema["properties"].items() if not v.get("description")]
        assert not bare, f"{path.name}: top-level keys without a description: {bare}"


def test_the_formats_page_gives_the_version_the_code_writes() -> None:
    from calib.calibration import SCHEMA_VERSION
    from calib.recording import SESSION_VERSION

    page = (ROOT / REFERENCE_DIR / "formats.md").read_text(encoding="utf-8")
    assert f"| `calibration.json` | `calib.calibration` | {SCHEMA_VERSION} (reads" in page
    assert f"| `session.json` | `calib.session` | {SESSION_VERSION} |" in page


def test_the_cli_reference_lists_every_command_and_option() -> None:
    import argparse

    from calib.cli import build_parser

    page = (ROOT / REFERENCE_DIR / "cli.md").read_text(encoding="utf-8")
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        section = page.split(f"## `calib {name}`\n", 1)[1].split("\n## ", 1)[0]
        for a in p._actions:
            for opt in a.option_strings if not isinstance(a, argparse._HelpAction) else ():
                assert f"`{opt}`" in section, f"calib {name} {opt}"
