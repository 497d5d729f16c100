"""Printable target generator and the ``calib target`` / ``calib detect`` commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.cli import main
from calib.detect import detect_one, load_image
from calib.errors import InvalidInputError
from calib.target import write_target


def test_png_target_has_the_stated_size_and_dpi(tmp_path):
    from PIL import Image

    path = write_target(tmp_path / "t.png", family="tag36h11", tag_id=3, size_mm=10.0, dpi=600)
    assert Image.open(path).info["dpi"] == pytest.approx((600, 600), abs=0.01)
    det = detect_one(load_image(path), tag_id=3)
    side = np.linalg.norm(np.diff(det.corners, axis=0, append=det.corners[:1]), axis=1)
    np.testing.assert_allclose(side, 10.0 / 25.4 * 600, atol=0.5)


def test_target_accepts_opencv_spelling_and_aruco(tmp_path):
    det = detect_one(load_image(write_target(tmp_path / "a.png", family="DICT_4X4_50",
                                             tag_id=7, size_mm=8, dpi=300)),
                     family="DICT_4X4_50")
    assert det.id == 7
    det = detect_one(load_image(write_target(tmp_path / "b.png", family="DICT_APRILTAG_36h11",
                                             tag_id=1, size_mm=8, dpi=300)),
                     backend="apriltag")
    assert det.id == 1


def test_vector_formats_carry_the_label(tmp_path):
    svg = write_target(tmp_path / "t.svg", tag_id=0, size_mm=12.5)
    text = svg.read_text()
    assert "<svg" in text and "12.5 mm" in text and "tag36h11" in text
    pdf = write_target(tmp_path / "t.pdf", tag_id=0)
    assert pdf.read_bytes().startswith(b"%PDF")


def test_vector_targets_have_the_exact_physical_size(tmp_path):
    import re

    svg = write_target(tmp_path / "t.svg", tag_id=0, size_mm=20.0).read_text()
    # the first patch after the page background is the black square, in points
    square = svg[svg.index('id="patch_2"'):]
    xy = np.array(re.findall(r"[ML] ([\d.]+) ([\d.]+)", square[: square.index("z")]), float)
    side_pt = xy.max(axis=0) - xy.min(axis=0)
    np.testing.assert_allclose(side_pt / 72 * 25.4, [20.0, 20.0], atol=1e-4)
    page = re.search(r'width="([\d.]+)pt" height="([\d.]+)pt"', svg).groups()
    pdf = write_target(tmp_path / "t.pdf", tag_id=0, size_mm=20.0).read_bytes()
    box = re.search(rb"/MediaBox \[ 0 0 ([\d.]+) ([\d.]+) \]", pdf).groups()
    np.testing.assert_allclose(np.array(box, float), np.array(page, float), atol=1e-3)


def test_target_errors(tmp_path):
    with pytest.raises(InvalidInputError, match=r"unsupported format '\.jpg'"):
        write_target(tmp_path / "t.jpg")
    with pytest.raises(InvalidInputError, match="unknown marker family"):
        write_target(tmp_path / "t.png", family="qr")
    with pytest.raises(InvalidInputError, match="size_mm must be > 0"):
        write_target(tmp_path / "t.png", size_mm=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(size_mm=-5.0), r"size_mm must be > 0 and <= 1000 \(mm, a finite number\), got -5\.0"),
        (dict(size_mm=float("nan")), "size_mm must be > 0 .* got nan"),
        (dict(size_mm=float("inf")), "size_mm must be > 0 .* got inf"),
        (dict(size_mm="10"), "size_mm must be > 0 .* got '10'"),
        (dict(dpi=0), r"dpi must be an integer in 72\.\.9600, got 0"),
        (dict(dpi=100_000), r"dpi must be an integer in 72\.\.9600, got 100000"),
        (dict(tag_id=587), r"tag id 587 out of range for family tag36h11 \(0\.\.586\)"),
        (dict(tag_id=-1), "tag id -1 out of range"),
        (dict(family="tagStandard41h12"), "not available in OpenCV"),
        (dict(size_mm=900.0, dpi=9600), "Mpx PNG .* write a .pdf or .svg"),
    ],
)
def test_target_bad_arguments_are_typed_errors(tmp_path, kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        write_target(tmp_path / "t.png", **kwargs)
    assert not (tmp_path / "t.png").exists()


def test_target_unwritable_output_names_the_file(tmp_path):
    (tmp_path / "taken.png").mkdir()
    with pytest.raises(InvalidInputError, match="cannot write target file .*taken.png"):
        write_target(tmp_path / "taken.png")
    (tmp_path / "plain_file").write_text("x")
    with pytest.raises(InvalidInputError, match="cannot write target file .*plain_file"):
        write_target(tmp_path / "plain_file" / "t.svg")


@pytest.mark.parametrize("args", [["--size-mm", "-5"], ["--size-mm", "inf"], ["--id", "587"],
                                  ["--dpi", "100000"]])
def test_cli_target_bad_arguments_exit_2_with_a_message(tmp_path, capsys, args):
    assert main(["target", *args, "--out", str(tmp_path / "t.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("calib target: error:") and "Traceback" not in err


def test_cli_target_then_detect_json(tmp_path, capsys):
    out = tmp_path / "target.png"
    assert main(["target", "--family", "tag36h11", "--id", "4", "--size-mm", "10",
                 "--dpi", "300", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["detect", str(out), str(out), "--json", "--tag-id", "4"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    rec = json.loads(lines[0])
    assert rec["image"] == str(out) and rec["detections"][0]["id"] == 4


def test_cli_detect_table_and_exit_codes(tmp_path, capsys):
    out = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    assert main(["detect", str(out), "--backend", "apriltag"]) == 0
    table = capsys.readouterr().out
    assert "t.png" in table and " 2 " in table
    blank = tmp_path / "blank.png"
    import cv2

    cv2.imwrite(str(blank), np.full((50, 50), 255, np.uint8))
    assert main(["detect", str(blank)]) == 1
    assert "no tag36h11 mark" in capsys.readouterr().out
    assert main(["detect", str(tmp_path / "missing.png"), "--json"]) == 2
    assert "does not exist" in json.loads(capsys.readouterr().out)["error"]
    assert main(["detect", str(out), "--family", "tag99"]) == 2
    assert "unknown marker family" in capsys.readouterr().err


def test_cli_detect_json_is_one_object_per_image_even_for_bad_files(tmp_path, capsys):
    import cv2

    good = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    nan = np.full((60, 60), 0.5, np.float32)
    nan[5, 5] = np.nan
    cv2.imwrite(str(tmp_path / "nan.tif"), nan)
    (tmp_path / "zero.png").write_bytes(b"")
    (tmp_path / "dir.png").mkdir()
    images = [good, tmp_path / "nan.tif", tmp_path / "zero.png", tmp_path / "dir.png", good]
    assert main(["detect", *map(str, images), "--json"]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(images)
    recs = [json.loads(line) for line in lines]
    assert [r["image"] for r in recs] == [str(p) for p in images]
    assert [len(r["detections"]) for r in recs] == [1, 0, 0, 0, 1]
    assert "nan.tif' cannot be used" in recs[1]["error"]
    assert "empty" in recs[2]["error"] and "directory" in recs[3]["error"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--tag-id", "9999"], "tag id 9999 out of range for family tag36h11 (0..586)"),
        (["--tag-id", "-2"], "tag id -2 out of range for family tag36h11"),
        (["--family", "tagStandard41h12"], "'tagStandard41h12' is not available in OpenCV"),
        (["--family", "DICT_4X4_50", "--backend", "apriltag"], "is an ArUco dictionary"),
    ],
)
def test_cli_detect_bad_arguments_fail_before_any_output(tmp_path, capsys, extra, message):
    out = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    for mode in ([], ["--json"]):
        assert main(["detect", str(out), *extra, *mode]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        assert message in captured.err


def test_cli_detect_json_names_the_canonical_family(tmp_path, capsys):
    out = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    assert main(["detect", str(out), "--family", "DICT_APRILTAG_36h11", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["family"] == "tag36h11" and rec["detections"][0]["family"] == "tag36h11"


def test_cli_detect_table_names_the_columns_u_v_in_pixels(tmp_path, capsys):
    out = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    assert main(["detect", str(out)]) == 0
    header = capsys.readouterr().out.splitlines()[0].split()
    assert header[:6] == ["image", "id", "u", "[px]", "v", "[px]"]


def test_cli_detect_warns_when_the_tag_id_is_in_view_twice(tmp_path, capsys):
    import cv2

    from calib.render import MarkSpec, homography_from_pose, render_marks

    marks = [MarkSpec("tag36h11", 0, 5.0, homography_from_pose((c, 150.0), 20.0))
             for c in (150.0, 450.0)]
    img = tmp_path / "two.png"
    cv2.imwrite(str(img), render_marks((600, 300), marks, seed=0).image)
    assert main(["detect", str(img), "--tag-id", "0"]) == 0
    captured = capsys.readouterr()
    assert (f"calib detect: warning: {img}: 2 marks with id 0 in view (at (150.0, 150.0), "
            "(450.0, 150.0) px): ambiguous" in captured.err)
    assert len(captured.out.splitlines()) == 3  # header and both marks
    assert main(["detect", str(img), "--tag-id", "0", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert len(rec["detections"]) == 2 and rec["warning"].startswith("2 marks with id 0")
    assert main(["detect", str(img)]) == 0  # without --tag-id both are simply listed
    assert "warning" not in capsys.readouterr().err


def test_an_empty_image_is_reported_once_not_wrapped_in_cannot_be_read(tmp_path, capsys):
    empty = tmp_path / "zero.png"
    empty.write_bytes(b"")
    assert main(["detect", str(empty), "--json"]) == 2
    err = json.loads(capsys.readouterr().out)["error"]
    assert err == f"image file {str(empty)!r} is empty (0 bytes)"


def test_cli_detect_warns_about_a_mark_whose_edges_were_not_refined(tmp_path, capsys,
                                                                    monkeypatch):
    """An unrefined detection (the library's quad, ~1 px) is never printed as if it were
    a sub-pixel centre: the table marks it, stderr and the JSON record warn."""
    from dataclasses import replace

    import calib.detect as det

    out = write_target(tmp_path / "t.png", tag_id=2, dpi=300)
    real = det.detect

    def unrefined(*args, **kw):
        return [replace(d, refined=False) for d in real(*args, **kw)]

    monkeypatch.setattr(det, "detect", unrefined)
    assert main(["detect", str(out)]) == 0
    cap = capsys.readouterr()
    assert "not refined" in cap.out
    assert "could not be refined" in cap.err and "id 2" in cap.err
    assert main(["detect", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["detections"][0]["refined"] is False
    assert "could not be refined" in rec["warning"]
    # the library's own refinement is not an edge fit: nothing to warn about
    assert main(["detect", str(out), "--refine", "library"]) == 0
    assert "could not be refined" not in capsys.readouterr().err
    monkeypatch.setattr(det, "detect", real)
    assert main(["detect", str(out)]) == 0
    cap = capsys.readouterr()
    assert "not refined" not in cap.out and "could not be refined" not in cap.err
