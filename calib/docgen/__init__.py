"""Reference pages generated from the code, so they cannot drift from it.

``python -m calib.docgen`` writes them under ``docs/reference/``; ``python -m calib.docgen
--check`` exits 1 naming every page that is out of date (tests/test_docs_reference.py
does the same check):

- ``config.md``: every configuration key (:mod:`calib.docgen.config_ref`),
- ``cli.md``: every command and option (:mod:`calib.docgen.cli_ref`),
- ``formats.md``: the files written, their schemas and versions
  (:mod:`calib.docgen.formats_ref`),
- ``api.md``: every public name of the script API (:mod:`calib.docgen.api_ref`).

``--images`` also makes the pictures under ``docs/images/`` (:mod:`calib.docgen.images`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["PAGES", "repo_root", "generate", "stale_pages", "main"]

#: Where the pages go, relative to the repository.
REFERENCE_DIR = Path("docs") / "reference"


def _config(root: Path) -> str:
    from calib.docgen.config_ref import config_page

    return config_page(root)


def _cli(root: Path) -> str:
    from calib.docgen.cli_ref import cli_page

    return cli_page()


def _api(root: Path) -> str:
    from calib.docgen.api_ref import api_page

    return api_page()


def _formats(root: Path) -> str:
    from calib.docgen.formats_ref import formats_page

    return formats_page(root)


#: file name -> generator(repository root) -> page text.
PAGES: dict[str, Callable[[Path], str]] = {
    "config.md": _config,
    "cli.md": _cli,
    "formats.md": _formats,
    "api.md": _api,
}


def repo_root() -> Path:
    """The repository this package runs from (an editable install or a checkout)."""
    return Path(__file__).resolve().parent.parent.parent


def generate(root: Path | None = None) -> dict[Path, str]:
    """Every page's path and its text as the code gives it now."""
    root = repo_root() if root is None else root
    return {root / REFERENCE_DIR / name: make(root).rstrip("\n") + "\n"
            for name, make in PAGES.items()}


def stale_pages(root: Path | None = None) -> list[Path]:
    """The pages whose file differs from what the code gives (or that are missing)."""
    return [p for p, text in generate(root).items()
            if not p.is_file() or p.read_text(encoding="utf-8") != text]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m calib.docgen [--check]``; returns the exit status."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m calib.docgen",
                                 description="Write (or check) the generated reference pages.")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if a page is out of date")
    ap.add_argument("--images", action="store_true",
                    help="also make the pictures under docs/images (runs a simulated session)")
    args = ap.parse_args(argv)
    root = repo_root()
    if args.images and not args.check:
        from calib.docgen.images import make_images

        for p in make_images(root):
            print(f"wrote {p.relative_to(root)}")
    if args.check:
        stale = stale_pages(root)
        for p in stale:
            print(f"{p.relative_to(root)} is out of date: run `python -m calib.docgen`",
                  file=sys.stderr)
        return 1 if stale else 0
    for p, text in generate(root).items():
        p.parent.mkdir(parents=True, exist_ok=True)
        if not p.is_file() or p.read_text(encoding="utf-8") != text:
            p.write_text(text, encoding="utf-8")
            print(f"wrote {p.relative_to(root)}")
    return 0
