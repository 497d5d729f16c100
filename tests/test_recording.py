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
