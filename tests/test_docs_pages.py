"""README.md as the front door and the guides under docs/ (issue 22 items 1-2): the two
commands at the top, a length a newcomer reads, a picture the project made, links that
resolve."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.docexamples import doc_files

ROOT = Path(__file__).resolve().parent.parent

#: The two commands README.md starts with (they must keep working on a fresh clone).
FIRST_COMMANDS = (
    "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/calib session",
    "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/python -m "
    "pytest -q",
)

#: The guides, each for one reader.
GUIDES = ("operator.md", "cell.md", "api.md", "offline.md", "concepts.md", "stages.md",
          "openpnp.md", "architecture.md")


def test_the_readme_starts_with_the_two_commands_and_ci_runs_its_test_command() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    commands = [ln for ln in lines[:15] if ln.startswith("python3 -m venv")]
    assert tuple(commands) == FIRST_COMMANDS
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert "python -m pytest -q" in ci


def test_the_readme_is_a_front_door_that_links_every_guide() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert 150 <= len(text.splitlines()) <= 250
    assert "## Calibrate your machine" in text
    steps = re.findall(r"(?m)^(\d+)\. \*\*", text.split("## Calibrate your machine")[1])
    assert steps == [str(i) for i in range(1, len(steps) + 1)] and len(steps) >= 6
    for guide in GUIDES:
        assert f"(docs/{guide})" in text, guide


@pytest.mark.parametrize("page", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_picture_resolves(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    text = re.sub(r"(?ms)^ *```.*?^ *```", "", text)  # not inside code blocks
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.exists():
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: links to nothing: {broken}"


def test_the_readme_picture_is_one_the_project_draws(tmp_path, reference_session) -> None:
    from calib.docgen.images import IMAGES, write_images

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    pictures = re.findall(r"!\[[^\]]*\]\((docs/images/[^)]+)\)", text)
    assert pictures and all(Path(p).name in IMAGES for p in pictures)
    made = write_images(reference_session, tmp_path)
    assert sorted(p.name for p in made) == sorted(IMAGES)
    for p in made:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_pictures_are_ones_the_project_draws(tmp_path, reference_session) -> None:
    from calib.docgen.images import IMAGES, write_images

    assert all((ROOT / "docs" / "images" / name).is_file() for name in IMAGES)
    made = write_images(reference_session, tmp_path)
    assert sorted(p.name for p in made) == sorted(IMAGES)
    for p in made:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def reference_session(tmp_path_factory) -> Path:
    """A small recording of the simulated cell (ideal lens, 3x3 points, 100x faster)."""
    from calib.cli import main
    from tests.test_check import fast_config_text

    folder = tmp_path_factory.mktemp("docs-images")
    cfg = folder / "sim.toml"
    cfg.write_text(fast_config_text(), encoding="utf-8")
    assert main(["session", str(cfg), "--out", str(folder / "run"), "-q"]) == 0
    return folder / "run" / "calibration.json"


def test_the_architecture_page_names_every_module() -> None:
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    modules = sorted(
        [f"calib.{p.stem}" for p in (ROOT / "calib").glob("*.py") if not p.stem.startswith("_")]
        + [f"calib.{p.name}" for p in (ROOT / "calib").iterdir()
           if (p / "__init__.py").is_file()]
        + [f"drivers.{p.stem}" for p in (ROOT / "drivers").glob("*.py")
           if not p.stem.startswith("_")])
    missing = [m for m in modules if not re.search(rf"{re.escape(m)}\b", text)]
    assert not missing, f"docs/architecture.md does not say what these are: {missing}"
