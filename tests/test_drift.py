"""Drift-check core: planning, drift vectors, the verdict, the history file."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.drift import (
    HISTORY_NAME,
    append_history,
    check_positions,
    drift_vectors,
    evaluate_drift,
    history_arrays,
    history_path,
    read_history,
    spread_points,
)
from calib.errors import InvalidInputError, RecordingError
from calib.transform import Transform2D


def _grid(nx: int = 5, ny: int = 5) -> np.ndarray:
    xs, ys = np.meshgrid(np.linspace(102.0, 110.8, nx), np.linspace(101.6, 108.2, ny))
    return np.column_stack([xs.ravel(), ys.ravel()])


def _truth(mirrored: bool = True) -> Transform2D:
    return Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                    scale=0.01, mirrored=mirrored)


# ------------------------------------------------------------------ planning
def test_spread_points_starts_at_the_centre_then_opposite_corners():
    c = _grid()
    got = c[spread_points(c, 3)]
    np.testing.assert_allclose(got[0], [106.4, 104.9])
    corners = {tuple(p) for p in got[1:]}
    assert corners in ({(102.0, 101.6), (110.8, 108.2)}, {(102.0, 108.2), (110.8, 101.6)})


def test_spread_points_five_reach_all_four_corners():
    c = _grid()
    got = {tuple(p) for p in c[spread_points(c, 5)][1:]}
    assert got == {(102.0, 101.6), (110.8, 108.2), (102.0, 108.2), (110.8, 101.6)}


def test_spread_points_caps_at_the_number_of_distinct_candidates():
    c = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    idx = spread_points(c, 10)
    assert len(idx) == 2 and len(set(idx.tolist())) == 2


def test_spread_points_rejects_zero_points():
    with pytest.raises(InvalidInputError, match="≥ 1"):
        spread_points(_grid(), 0)


def test_check_positions_revisit_recorded_points():
    rec = _grid()
    pos = check_positions(_truth(), "fixed_camera", 3, recorded_stage=rec)
    assert len(pos) == 3
    assert all(any(np.allclose(p, r) for r in rec) for p in pos)


@pytest.mark.parametrize("mode", ["fixed_camera", "camera_on_stage"])
def test_planned_check_positions_put_the_mark_inside_the_margin(mode):
    t = _truth() if mode == "fixed_camera" else Transform2D.from_xytheta(
        -6.4, 5.1, 0.7, target="head", source="pixel", scale=0.01, mirrored=True)
    mark = np.array([50.0, 40.0])
    pos = check_positions(t, mode, 9, image_size=(1280, 1024), fixed_mark_xy=mark,
                          margin=0.25)
    assert len(pos) == 9
    # where the mark then appears in the image
    tgt = pos if mode == "fixed_camera" else mark - pos
    uv = t.inverse().apply(tgt)
    assert np.all(uv[:, 0] >= 0.25 * 1279 - 1e-6) and np.all(uv[:, 0] <= 0.75 * 1279 + 1e-6)
    assert np.all(uv[:, 1] >= 0.25 * 1023 - 1e-6) and np.all(uv[:, 1] <= 0.75 * 1023 + 1e-6)
    np.testing.assert_allclose(uv[0], [639.5, 511.5], atol=1e-6)  # the first is the centre


def test_check_positions_without_points_or_image_size_is_an_error():
    with pytest.raises(InvalidInputError, match="image_size"):
        check_positions(_truth(), "fixed_camera", 3)


def test_check_positions_rejects_zero_points():
    with pytest.raises(InvalidInputError, match="--points"):
        check_positions(_truth(), "fixed_camera", 0, recorded_stage=_grid())


# ------------------------------------------------------------------ drift vectors
@settings(max_examples=60, deadline=None)
@given(
    ox=st.floats(-0.5, 0.5), oy=st.floats(-0.5, 0.5), th=st.floats(-180, 180),
    lam=st.floats(0.002, 0.05), mirrored=st.booleans(),
    mode=st.sampled_from(["fixed_camera", "camera_on_stage"]),
)
def test_a_moved_camera_shows_as_minus_its_offset_at_every_point(ox, oy, th, lam, mirrored,
                                                                  mode):
    frame = "stage" if mode == "fixed_camera" else "head"
    stored = Transform2D.from_xytheta(3.0, -2.0, th, target=frame, source="pixel", scale=lam,
                                      mirrored=mirrored)
    moved = Transform2D.from_xytheta(ox, oy, 0.0, target=frame, source=frame) @ stored
    mark = np.array([20.0, 30.0])
    s = np.random.default_rng(0).uniform(-5, 5, size=(7, 2))
    tgt = s if mode == "fixed_camera" else mark - s
    uv = moved.inverse().apply(tgt)  # what the camera now sees
    d = drift_vectors(stored, mode, uv, s, mark)
    np.testing.assert_allclose(d, np.tile([-ox, -oy], (7, 1)), atol=1e-9)


def test_exact_predictions_give_zero_drift():
    t = _truth()
    s = _grid()
    d = drift_vectors(t, "fixed_camera", t.inverse().apply(s), s)
    np.testing.assert_allclose(d, 0.0, atol=1e-10)


def test_drift_vectors_reject_mismatched_lengths():
    with pytest.raises(InvalidInputError, match="3 pixel positions but 2"):
        drift_vectors(_truth(), "fixed_camera", np.zeros((3, 2)), np.zeros((2, 2)))


# ------------------------------------------------------------------ verdict
def test_evaluate_drift_statistics():
    d = np.array([[0.003, 0.004], [0.0, 0.0], [-0.006, 0.008]])
    r = evaluate_drift(d, 0.02, sigma_mm=[1e-4, 2e-4, 3e-4])
    np.testing.assert_allclose(r.norms_mm, [0.005, 0.0, 0.01])
    assert r.max_mm == pytest.approx(0.01)
    assert r.rms_mm == pytest.approx(math.sqrt((0.005**2 + 0.01**2) / 3))
    np.testing.assert_allclose(r.mean_mm, [-0.001, 0.004])
    np.testing.assert_allclose(r.sigma_mm, [1e-4, 2e-4, 3e-4])
    assert r.passed


def test_the_worst_point_decides():
    d = np.array([[0.001, 0.0], [0.0105, 0.0]])
    assert not evaluate_drift(d, 0.01).passed
    assert evaluate_drift(d, 0.0105).passed


def test_evaluate_drift_rejects_no_points_and_bad_tolerance():
    with pytest.raises(InvalidInputError, match="no drift measurements"):
        evaluate_drift(np.zeros((0, 2)), 0.01)
    with pytest.raises(InvalidInputError, match="tolerance must be > 0"):
        evaluate_drift(np.zeros((1, 2)), 0.0)


# ------------------------------------------------------------------ history
def _entry(i: int, passed: bool = True) -> dict:
    return {"time": f"2026-12-{10 + i:02d}T08:00:00+00:00", "max_mm": 0.001 * (i + 1),
            "rms_mm": 0.0005 * (i + 1), "mean_mm": np.array([0.0001 * i, -0.0001 * i]),
            "tolerance_mm": 0.01, "passed": passed, "points": [], "sigma": math.nan}


def test_history_appends_one_line_per_check_and_reads_back(tmp_path):
    p = tmp_path / HISTORY_NAME
    for i in range(3):
        append_history(p, _entry(i, passed=i != 1))
    lines = p.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 3
    entries, bad = read_history(p)
    assert bad == []
    assert [e["max_mm"] for e in entries] == [0.001, 0.002, 0.003]
    assert [e["passed"] for e in entries] == [True, False, True]
    assert entries[2]["mean_mm"] == [0.0002, -0.0002]
    assert entries[0]["sigma"] is None  # NaN is written as null


def test_a_crash_mid_write_loses_only_the_partial_line(tmp_path):
    p = tmp_path / HISTORY_NAME
    append_history(p, _entry(0))
    append_history(p, _entry(1))
    before = p.read_bytes()
    with open(p, "ab") as fh:  # a writer killed half-way through its line
        fh.write(b'{"schema":"calib.drift","schema_version":1,"time":"2026-')
    append_history(p, _entry(2))
    assert p.read_bytes().startswith(before)  # earlier lines untouched
    entries, bad = read_history(p)
    assert [e["max_mm"] for e in entries] == [0.001, 0.002, 0.003]
    assert bad == [3]


def test_history_skips_lines_of_other_schemas(tmp_path):
    p = tmp_path / HISTORY_NAME
    p.write_text(json.dumps({"schema": "something.else"}) + "\n[1, 2]\n", encoding="utf-8")
    append_history(p, _entry(0))
    entries, bad = read_history(p)
    assert len(entries) == 1 and bad == [2]


def test_garbage_in_the_middle_of_the_history_is_skipped_and_numbered(tmp_path):
    p = tmp_path / HISTORY_NAME
    append_history(p, _entry(0))
    with open(p, "ab") as fh:
        fh.write(b"garbage {{{ \x00\xff\n")
    append_history(p, _entry(1))
    entries, bad = read_history(p)
    assert [e["max_mm"] for e in entries] == [0.001, 0.002] and bad == [2]


@pytest.mark.parametrize("change", [
    {"time": "not a time"}, {"time": 5}, {"max_mm": "abc"}, {"rms_mm": [1]},
    {"tolerance_mm": True}, {"mean_mm": 5}, {"mean_mm": [1.0]}, {"mean_mm": ["a", "b"]},
    {"passed": "no"}, {"passed": None},
])
def test_a_check_with_fields_of_the_wrong_type_is_a_bad_line(tmp_path, change):
    p = tmp_path / HISTORY_NAME
    append_history(p, _entry(0))
    e = {"schema": "calib.drift", **_entry(1), "mean_mm": [0.0, 0.0]}
    p.open("a", encoding="utf-8").write(json.dumps({**e, **change}) + "\n")
    append_history(p, _entry(2))
    entries, bad = read_history(p)
    assert [x["max_mm"] for x in entries] == [0.001, 0.003] and bad == [2]


def test_an_empty_history_file_is_empty(tmp_path):
    p = tmp_path / HISTORY_NAME
    p.write_bytes(b"")
    assert read_history(p) == ([], [])
    p.write_bytes(b"\n\n  \n")
    assert read_history(p) == ([], [])


def test_history_arrays_take_a_time_without_offset_as_utc():
    a = history_arrays([_entry(0), {**_entry(1), "time": "2026-12-11T09:00:00"}])
    assert a["time"][1].utcoffset().total_seconds() == 0
    assert (a["time"][1] - a["time"][0]).total_seconds() == 25 * 3600


def test_missing_history_is_empty(tmp_path):
    assert read_history(tmp_path / "nope.jsonl") == ([], [])


def test_unwritable_history_names_the_file(tmp_path):
    target = tmp_path / "no_such_dir" / HISTORY_NAME
    with pytest.raises(RecordingError, match="no_such_dir"):
        append_history(target, _entry(0))


@pytest.mark.skipif(os.name != "posix", reason="O_APPEND semantics checked on POSIX only")
def test_history_file_is_only_ever_appended(tmp_path):
    p = tmp_path / HISTORY_NAME
    append_history(p, _entry(0))
    ino = p.stat().st_ino
    append_history(p, _entry(1))
    assert p.stat().st_ino == ino  # same file, not replaced by a rewrite


def test_history_path_is_beside_the_calibration(tmp_path):
    assert history_path(tmp_path / "calibration.json") == tmp_path / HISTORY_NAME
    assert history_path(tmp_path) == tmp_path / HISTORY_NAME


def test_history_arrays_for_plotting():
    a = history_arrays([_entry(0), {"time": "not a time"}, _entry(1, passed=False)])
    assert len(a["time"]) == 2 and a["time"][0] < a["time"][1]
    np.testing.assert_allclose(a["max_mm"], [0.001, 0.002])
    assert a["passed"].tolist() == [True, False]
    assert a["mean_mm"].shape == (2, 2)


def test_each_appended_check_is_fsynced_once_whole(tmp_path, monkeypatch):
    import calib.drift as drift

    p = tmp_path / HISTORY_NAME
    sizes: list[int] = []
    real = os.fsync

    def spy(fd: int) -> None:
        sizes.append(os.fstat(fd).st_size)
        real(fd)

    monkeypatch.setattr(drift.os, "fsync", spy)
    append_history(p, _entry(0))
    append_history(p, _entry(1))
    assert len(sizes) == 2  # one fsync per check, after its whole line is written
    assert sizes[1] == p.stat().st_size and sizes[0] == len(p.read_bytes().splitlines(True)[0])
    append_history(p, _entry(2), fsync=False)
    assert len(sizes) == 2


def test_a_line_nested_too_deeply_is_a_bad_line(tmp_path):
    p = tmp_path / HISTORY_NAME
    append_history(p, _entry(0))
    with open(p, "ab") as fh:
        fh.write(b"[" * 100_000 + b"]" * 100_000 + b"\n")
    append_history(p, _entry(1))
    entries, bad = read_history(p)
    assert [e["max_mm"] for e in entries] == [0.001, 0.002] and bad == [2]
