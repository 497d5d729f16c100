"""The session folder: atomic writes, records, poses.csv, resume, reading other tools' CSVs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib.errors import RecordingError
from calib.plan import PlannedPoint
from calib.recording import (
    POSES_COLUMNS,
    FrameObs,
    PointRecord,
    Recording,
    atomic_write_bytes,
    atomic_write_json,
    read_poses,
)

PLAN = [PlannedPoint(i, "grid", 10.0 + i, 20.0, None) for i in range(4)]


def record(i: int, k: int = 2) -> PointRecord:
    frames = [FrameObs(Recording.image_name(i, j), True, None, [100.0 + i, 50.0],
                       [[0, 0], [1, 0], [1, 1], [0, 1]], 1.0) for j in range(k)]
    return PointRecord(i, "grid", {"x": 10.0 + i, "y": 20.0, "theta": None},
                       {"x": 10.0 + i, "y": 20.0, "theta": None}, frames,
                       center=[100.0 + i, 50.0], scatter_px=[0.01, 0.02], n_ok=k,
                       time="2026-12-13T00:00:00+00:00")


def new(tmp_path: Path) -> Recording:
    return Recording.create(tmp_path / "s", config_text="# cfg\n", plan=PLAN,
                            meta={"cell": {"name": "t"}})


def test_atomic_write_leaves_the_old_file_when_the_write_fails(tmp_path: Path) -> None:
    p = tmp_path / "a.json"
    atomic_write_json(p, {"v": 1})

    with pytest.raises(TypeError):
        atomic_write_bytes(p, object())  # type: ignore[arg-type]
    assert json.loads(p.read_text()) == {"v": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["a.json"]  # no temporary left behind


def test_atomic_json_writes_nan_as_null(tmp_path: Path) -> None:
    atomic_write_json(tmp_path / "n.json", {"a": float("nan"), "b": np.float64(2.0),
                                            "c": np.array([1.0, np.inf])})
    assert json.loads((tmp_path / "n.json").read_text()) == {"a": None, "b": 2.0,
                                                             "c": [1.0, None]}


def test_create_writes_metadata_config_and_an_empty_poses_csv(tmp_path: Path) -> None:
    rec = new(tmp_path)
    meta = json.loads((rec.folder / "session.json").read_text())
    assert meta["schema"] == "calib.session" and meta["status"] == "running"
    assert len(meta["plan"]) == 4 and meta["cell"]["name"] == "t"
    assert (rec.folder / "config.toml").read_text() == "# cfg\n"
    assert (rec.folder / "poses.csv").read_text().strip() == ",".join(POSES_COLUMNS)


def test_a_session_folder_is_never_overwritten(tmp_path: Path) -> None:
    new(tmp_path)
    with pytest.raises(RecordingError, match="exists and is not empty; a session is never"):
        new(tmp_path)


def test_committed_points_are_read_back_and_pending_continues_after_them(tmp_path: Path) -> None:
    rec = new(tmp_path)
    for i in (0, 1):
        rec.write_images(i, [np.full((4, 5), 7, np.uint8)] * 2)
        rec.commit_point(record(i))
    again = Recording.open(rec.folder)
    assert sorted(again.records) == [0, 1]
    assert again.records[1].center == [101.0, 50.0]
    assert [p.index for p in again.pending()] == [2, 3]
    rows = read_poses(rec.folder / "poses.csv")
    assert [(r.image, r.x, r.point) for r in rows] == [
        ("images/p0000_f0.png", 10.0, 0), ("images/p0000_f1.png", 10.0, 0),
        ("images/p0001_f0.png", 11.0, 1), ("images/p0001_f1.png", 11.0, 1)]
    assert all(r.theta is None for r in rows)
    import cv2

    assert cv2.imread(str(rec.folder / rows[0].image), cv2.IMREAD_UNCHANGED).shape == (4, 5)


def test_open_repairs_a_poses_csv_left_behind_by_a_kill(tmp_path: Path) -> None:
    rec = new(tmp_path)
    rec.commit_point(record(0))
    # a kill between the record and poses.csv: the record exists, poses.csv is stale
    (rec.folder / "points" / "p0001.json").write_text(json.dumps(record(1).to_dict()))
    (rec.folder / "points" / ".p0002.json.999.tmp").write_text("{partial")
    again = Recording.open(rec.folder)
    assert {r.point for r in read_poses(rec.folder / "poses.csv")} == {0, 1}
    assert not list((rec.folder / "points").glob(".*.tmp"))
    assert [p.index for p in again.pending()] == [2, 3]


def test_open_names_the_malformed_file(tmp_path: Path) -> None:
    rec = new(tmp_path)
    (rec.folder / "points" / "p0000.json").write_text("{\n  bad")
    with pytest.raises(RecordingError, match=r"p0000.json: invalid JSON at line 2"):
        Recording.open(rec.folder)
    with pytest.raises(RecordingError, match="not a session folder"):
        Recording.open(tmp_path)


def test_status_is_updated_in_session_json(tmp_path: Path) -> None:
    rec = new(tmp_path)
    rec.set_status("interrupted")
    assert json.loads((rec.folder / "session.json").read_text())["status"] == "interrupted"


def test_minimal_three_column_poses_csv_is_read(tmp_path: Path) -> None:
    p = tmp_path / "poses.csv"
    p.write_text("image,x,y\na.png,1.5,2\nb.png,3,4.25\n\n")
    rows = read_poses(p)
    assert [(r.image, r.x, r.y, r.theta, r.point, r.line) for r in rows] == [
        ("a.png", 1.5, 2.0, None, None, 2), ("b.png", 3.0, 4.25, None, None, 3)]


def test_theta_column_is_optional_per_row(tmp_path: Path) -> None:
    p = tmp_path / "poses.csv"
    p.write_text("Image, X, Y, Theta\na.png,1,2,\nb.png,1,2,30\n")
    assert [r.theta for r in read_poses(p)] == [None, 30.0]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("image,x\na.png,1\n", r"poses.csv:1: header lacks column\(s\) y"),
        ("image,x,y\na.png,1,abc\n", r"poses.csv:2: column 'y': expected a number, got 'abc'"),
        ("image,x,y\na.png,1,2\nb.png,1\n", r"poses.csv:3: expected 3 columns"),
        ("image,x,y\na.png,1,nan\n", r"poses.csv:2: column 'y': expected a finite number"),
        ("image,x,y,point\na.png,1,2,x\n", r"poses.csv:2: column 'point': expected an integer"),
        ("image,x,y\n,1,2\n", r"poses.csv:2: column 'image': empty file name"),
        ("image,x,y\n", r"poses.csv: no data rows"),
        ("", r"poses.csv: empty file"),
        ("image,x,y,x\na.png,1,2,3\n", r"poses.csv:1: column\(s\) x appear more than once"),
    ],
)
def test_bad_poses_csv_names_file_line_and_column(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "poses.csv"
    p.write_text(text)
    with pytest.raises(RecordingError, match=match):
        read_poses(p)


def test_missing_poses_csv_says_what_is_needed(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="needs poses.csv with columns image,x,y"):
        read_poses(tmp_path / "poses.csv")


def test_point_record_round_trips(tmp_path: Path) -> None:
    r = record(3)
    assert PointRecord.from_dict(r.to_dict()) == r
    with pytest.raises(RecordingError, match="not a point record"):
        PointRecord.from_dict({"schema": "other"}, where="x.json")


def test_foreign_poses_csv_with_bom_crlf_and_extra_columns_is_read(tmp_path: Path) -> None:
    p = tmp_path / "poses.csv"
    p.write_bytes("\ufeffid,Image,X,Y,note\r\n7,a.png,1.5,2,first\r\n8,b.png,3,4,\r\n"
                  .encode("utf-8"))
    rows = read_poses(p)
    assert [(r.image, r.x, r.y, r.theta, r.line) for r in rows] == [
        ("a.png", 1.5, 2.0, None, 2), ("b.png", 3.0, 4.0, None, 3)]


def test_a_session_folder_that_cannot_be_created_is_a_recording_error(tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(RecordingError, match=r"a_file/s: cannot create the session folder"):
        Recording.create(tmp_path / "a_file" / "s", config_text="", plan=[], meta={})


# ------------------------------------------------------------------ temporary files, fsync
def _spy_open(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int]]:
    import os

    calls: list[tuple[str, int]] = []
    real = os.open

    def spy(path, flags, *a, **kw):  # type: ignore[no-untyped-def]
        calls.append((str(path), flags))
        return real(path, flags, *a, **kw)

    monkeypatch.setattr(os, "open", spy)
    return calls


def test_temporary_files_are_created_exclusively_under_unpredictable_names(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    calls = _spy_open(monkeypatch)
    for _ in range(3):
        atomic_write_bytes(tmp_path / "a.bin", b"x")
    tmps = [(p, f) for p, f in calls if p.endswith(".tmp")]
    assert len(tmps) == 3 and len({p for p, _ in tmps}) == 3  # a new random name each time
    for p, flags in tmps:
        assert Path(p).parent == tmp_path and Path(p).name.startswith(".a.bin.")
        assert str(os.getpid()) not in Path(p).name.split(".")[-2]
        assert flags & os.O_CREAT and flags & os.O_EXCL
        assert flags & getattr(os, "O_NOFOLLOW", 0) == getattr(os, "O_NOFOLLOW", 0)
    assert [f.name for f in tmp_path.iterdir()] == ["a.bin"]


@pytest.mark.skipif(not hasattr(__import__("os"), "symlink"), reason="needs symlinks")
def test_a_symlink_planted_at_a_temporary_name_is_never_followed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import secrets

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    names = iter(["0" * 16, "1" * 16])  # the first name is taken by the attacker's link
    monkeypatch.setattr(secrets, "token_hex", lambda n: next(names))
    os.symlink(victim, tmp_path / f".out.json.{'0' * 16}.tmp")
    atomic_write_json(tmp_path / "out.json", {"v": 2})
    assert victim.read_text() == "keep me"
    assert json.loads((tmp_path / "out.json").read_text()) == {"v": 2}
    assert (tmp_path / "out.json").is_file() and not (tmp_path / "out.json").is_symlink()


@pytest.mark.skipif(__import__("os").name != "posix", reason="POSIX permission bits")
def test_atomically_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    import os

    old = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "m.bin", b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "m.bin").stat().st_mode & 0o777 == 0o644


def _count_fsync(monkeypatch: pytest.MonkeyPatch, module: object) -> list[int]:
    """Patch ``module.os.fsync``; each call records the size of the file behind the fd."""
    import os

    seen: list[int] = []
    real = os.fsync

    def spy(fd: int) -> None:
        seen.append(os.fstat(fd).st_size)
        real(fd)

    monkeypatch.setattr(module.os, "fsync", spy)  # type: ignore[attr-defined]
    return seen


def test_fsync_flushes_the_data_before_the_rename(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import calib.recording as recording

    seen = _count_fsync(monkeypatch, recording)
    atomic_write_bytes(tmp_path / "f.bin", b"payload")
    assert seen == []  # not asked for
    atomic_write_bytes(tmp_path / "f.bin", b"payload2", fsync=True)
    assert seen == [len(b"payload2")]  # the whole content was written when fsync ran


def test_a_recording_with_fsync_syncs_the_record_and_poses_csv_of_every_point(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import calib.recording as recording

    rec = Recording.create(tmp_path / "s", config_text="# cfg\n", plan=PLAN,
                           meta={"cell": {"name": "t"}}, fsync=True)
    seen = _count_fsync(monkeypatch, recording)
    rec.commit_point(record(0))
    rec.commit_point(record(1))
    # points/p0000.json, poses.csv, points/p0001.json, poses.csv, each complete
    assert len(seen) == 4
    assert seen[2:] == [(rec.folder / "points" / "p0001.json").stat().st_size,
                        (rec.folder / "poses.csv").stat().st_size]
    again = Recording.open(rec.folder, fsync=True)
    n = len(seen)
    again.commit_point(record(2))
    assert len(seen) == n + 2


def test_a_file_in_place_of_the_session_folder_is_named_as_a_file(tmp_path: Path) -> None:
    f = tmp_path / "taken.txt"
    f.write_text("mine")
    with pytest.raises(RecordingError, match=r"taken.txt: is a file, not a folder; .* --out"):
        Recording.create(f, config_text="", plan=PLAN, meta={})
    assert f.read_text() == "mine"
