"""``calib report``: a self-contained HTML report of a simulated session, checked as
HTML, as figures, and in a real headless browser (Chromium) when one is installed."""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

import calib
from calib.cli import main
from calib.drift import HISTORY_NAME, append_history
from calib.errors import CalibrationFileError
from calib.report import (
    N_THUMBS,
    draw_detection,
    gather,
    refit,
    residuals_in_image_axes,
    sigma_grid,
    worst_points,
    write_report,
)
from calib.transform import Transform2D
from tests.simcfg import ideal_sim_text

REPO = Path(__file__).resolve().parent.parent
IMG_RE = re.compile(r'<img [^>]*id="([^"]+)"[^>]*src="data:image/png;base64,([^"]*)"')


def fast_config_text() -> str:
    """configs/sim.toml's cell through an ideal lens on the explicit area (tests/simcfg.py),
    100× faster: a 3×3 grid, 2 frames per point, three θ points."""
    text = ideal_sim_text()
    text = re.sub(r"(?m)^time_scale = .*$", "time_scale = 0.01", text)
    text = re.sub(r"(?m)^nx = \d+", "nx = 3", text)
    text = re.sub(r"(?m)^ny = \d+", "ny = 3", text)
    text = re.sub(r"(?m)^frames_per_point = \d+", "frames_per_point = 2", text)
    return re.sub(r"(?m)^theta_deg = \[.*\]", "theta_deg = [-40.0, 0.0, 40.0]", text)


OUTLIER_INDEX = 4
OUTLIER_MM = 0.1


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """A simulated session, re-solved with one point's stage read-back 0.1 mm off (an
    outlier the fit must reject), and two drift checks in its history."""
    from calib.calibration import write_calibration
    from calib.config import parse_config
    from calib.observe import observations_from_records
    from calib.recording import Recording
    from calib.rig import truth_transform
    from calib.session import run_session
    from calib.solve import solve, solve_settings

    d = tmp_path_factory.mktemp("report")
    cfg_path = d / "cell.toml"
    cfg_path.write_text(fast_config_text(), encoding="utf-8")
    cfg = parse_config(cfg_path.read_text(), path=cfg_path)
    res = run_session(cfg, out=d / "session", quiet=True)
    rec = Recording.open(res.folder)
    rec.records[OUTLIER_INDEX].readback["x"] += OUTLIER_MM
    obs, skipped = observations_from_records(list(rec.records.values()))
    old = res.solution.data
    meta = {**{k: old[k] for k in ("cell", "camera", "mark", "source")},
            "truth_transform": truth_transform(cfg, commanded=True)}
    sol = solve(obs, solve_settings(cfg), skipped=skipped, image_size=(1280, 1024), meta=meta)
    write_calibration(res.folder / "calibration.json", sol.data)
    for i, (mx, ok) in enumerate([(0.0004, True), (0.013, False)]):
        append_history(res.folder / HISTORY_NAME, {
            "time": f"2026-12-1{i + 1}T09:00:00+00:00", "max_mm": mx, "rms_mm": mx / 2,
            "mean_mm": [mx / 2, 0.0], "tolerance_mm": 0.01, "passed": ok, "points": []})
    return res.folder


@pytest.fixture(scope="module")
def report(session) -> tuple[Path, str]:
    p = write_report(session)
    return p, p.read_text(encoding="utf-8")


def _images(text: str) -> dict[str, np.ndarray]:
    out = {}
    for ident, b64 in IMG_RE.findall(text):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None, f"{ident}: not a PNG"
        out[ident] = img
    return out


# ------------------------------------------------------------------ the HTML
def test_report_is_written_beside_the_calibration(session, report):
    assert report[0] == session / "report.html"


def test_report_is_self_contained(report):
    text = report[1]
    assert not re.search(r'(src|href)\s*=\s*["\']?(https?:|//)', text)
    assert "<link" not in text and "@import" not in text
    srcs = re.findall(r'<img [^>]*src="([^"]{0,30})', text)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)


def test_report_has_every_plot_as_a_decodable_png(report):
    imgs = _images(report[1])
    for ident in ("fig-quiver", "fig-histogram", "fig-sigma", "fig-history"):
        assert ident in imgs, ident
        h, w = imgs[ident].shape[:2]
        assert w >= 400 and h >= 250
        assert imgs[ident].std() > 5  # not a blank canvas
    thumbs = [k for k in imgs if k.startswith("thumb-")]
    assert len(thumbs) == N_THUMBS


def test_the_outlier_is_rejected_marked_and_shown_first(session, report):
    text = report[1]
    cal = calib.load(session)
    rejected = [p["index"] for p in cal.points if p["used"] and not p["inlier"]]
    assert rejected == [OUTLIER_INDEX]
    rows = re.findall(r"<tr class='outlier'><td>(\d+)</td>", text)
    assert rows == [str(OUTLIER_INDEX)]
    assert worst_points(cal.points)[0]["index"] == OUTLIER_INDEX
    first_thumb = re.search(r'id="thumb-(\d+)"', text)
    assert first_thumb and int(first_thumb.group(1)) == OUTLIER_INDEX
    row = re.search(rf"<tr class='outlier'><td>{OUTLIER_INDEX}</td>.*?</tr>", text)
    assert row and row.group(0).endswith("<td class=l>OUTLIER</td></tr>")
    assert text.count("<td class=l>OUTLIER</td>") == 1
    caption = re.search(rf'id="thumb-{OUTLIER_INDEX}"[^>]*><figcaption>(.*?)</figcaption>', text)
    assert caption and re.match(rf"point {OUTLIER_INDEX}: \|r\| [\d.]+ µm <span class=bad>"
                                r"outlier</span><br>", caption.group(1))


def test_report_states_parameters_model_mount_and_rotation_centre(session, report):
    text = report[1]
    cal = calib.load(session)
    p = cal.params
    assert f"{p['x'].value:.10g}" in text
    assert f"{p['scale'].value * 1000:.10g}" in text  # scale in µm/px
    assert "fixed_camera" in text and "mirrored" in text
    assert re.search(r"<table id=models>.*similarity.*affine.*projective", text, re.S)
    rc = cal.rotation_centre
    assert rc is not None
    assert f"{rc.stage[0]:.5f}" in text and f"{rc.pixel[0]:.3f}" in text
    assert "vs simulated truth" in text


def test_sigma_map_refit_reproduces_the_stored_covariance(session):
    cal = calib.load(session)
    res = refit(cal)
    assert res is not None
    sm = cal.data["sigma_map"]
    uu, vv = np.meshgrid(sm["u"], sm["v"])
    got = res.predict_sigma(np.column_stack([uu.ravel(), vv.ravel()])).reshape(uu.shape)
    # the covariance part (the model term beyond the reach needs the compared models)
    np.testing.assert_allclose(got, np.array(sm.get("data_sigma_mm", sm["sigma_mm"])),
                               rtol=1e-6)
    u, v, s, how = sigma_grid(cal)
    assert how == "refit" and s.shape == (len(v), len(u))
    # smallest near the measured points' centroid, largest in a corner
    pts = np.array([q["pixel"] for q in cal.points if q["used"] and q["inlier"]])
    iv, iu = np.unravel_index(np.argmin(s), s.shape)
    assert np.hypot(u[iu] - pts[:, 0].mean(), v[iv] - pts[:, 1].mean()) < 150
    assert np.argmax(s) in (0, s.shape[1] - 1, s.size - s.shape[1], s.size - 1)


def test_sigma_map_falls_back_to_the_stored_map_without_points(session, tmp_path):
    d = json.loads((session / "calibration.json").read_text())
    d["points"] = []
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    u, v, s, how = sigma_grid(calib.load(p))
    assert how == "stored"
    assert np.nanmin(s) == pytest.approx(np.min(d["sigma_map"]["sigma_mm"]), rel=0.05)


def test_a_lone_calibration_json_still_gives_a_report(session, tmp_path):
    d = json.loads((session / "calibration.json").read_text())
    d["source"] = {"kind": "session", "folder": str(tmp_path / "gone")}
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    out = write_report(p, tmp_path / "r.html")
    text = out.read_text(encoding="utf-8")
    assert "image not available" in text  # no images anywhere: captions say so
    assert 'id="thumb-' not in text
    note = re.search(r"<div class=warn>(images of (\d+) of the (\d+) worst points not "
                     r"found[^<]*)</div>", text)
    assert note and note.group(2) == note.group(3) == str(N_THUMBS)
    assert str(tmp_path) in note.group(1) and str(tmp_path / "gone") in note.group(1)
    assert note.start() < text.index("<h2>Summary")
    assert "fig-quiver" in text and "No drift checks yet" in text


def test_a_failed_calibration_is_flagged_at_the_top(session, tmp_path):
    d = json.loads((session / "calibration.json").read_text())
    why = ["fit RMS 6.93 µm exceeds tolerances.max_rms_mm = 5 µm",
           "16 of 26 points rejected as outliers (62% > 20%)"]
    d.update(accepted=False, failed_checks=why, warnings=[*d.get("warnings", []), *why])
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    text = write_report(p).read_text(encoding="utf-8")
    assert "<title>NOT ACCEPTED" in text and "<h1>NOT ACCEPTED" in text
    banner = re.search(r"<div class=failed id=not-accepted>(.*?)</div>", text, re.S)
    assert banner and banner.start() < text.index("<h2>Summary")
    for w in why:
        assert html.escape(w) in banner.group(1)
        assert text.count(f"<div class=warn>{html.escape(w)}</div>") == 0  # not twice
    assert re.search(r"<td>status</td><td class=bad>NOT ACCEPTED", text)


def test_an_accepted_calibration_has_no_failure_banner(report):
    text = report[1]
    assert "not-accepted" not in text and "NOT ACCEPTED" not in text
    assert "<td>status</td><td>accepted</td>" in text


def test_a_calibration_written_elsewhere_finds_the_images_of_its_source(session, tmp_path):
    p = tmp_path / "calibration.json"  # like calib recalibrate DIR --out FILE
    shutil.copy(session / "calibration.json", p)
    text = write_report(p).read_text(encoding="utf-8")
    assert len(re.findall(r'id="thumb-', text)) == N_THUMBS
    assert "worst points not found" not in text


def test_thumbnails_redetect_without_point_records(session, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst, ignore=shutil.ignore_patterns("points"))
    inp = gather(dst)
    assert inp.records == {}
    text = write_report(dst).read_text(encoding="utf-8")
    assert len(re.findall(r'id="thumb-', text)) == N_THUMBS


def test_unreadable_history_lines_are_noted_not_fatal(session, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst)
    with open(dst / HISTORY_NAME, "ab") as fh:
        fh.write(b'{"schema":"calib.drift","ti')
    text = write_report(dst).read_text(encoding="utf-8")
    assert "line(s) 3 unreadable" in text and 'id="fig-history"' in text


def test_a_history_with_garbage_and_mistyped_lines_still_gives_a_report(session, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst)
    lines = (dst / HISTORY_NAME).read_text(encoding="utf-8").splitlines()
    good = json.loads(lines[1])
    odd = [b"garbage {{{ \x00", b"[1, 2]",
           json.dumps({**good, "mean_mm": 5, "passed": "no"}).encode(),
           json.dumps({**good, "time": "2026-12-12T10:00:00"}).encode()]  # no offset
    (dst / HISTORY_NAME).write_bytes(b"\n".join([lines[0].encode(), *odd, lines[1].encode()])
                                     + b"\n")
    text = write_report(dst).read_text(encoding="utf-8")
    assert "line(s) 2, 3, 4 unreadable" in text
    assert 'id="fig-history"' in text and "3 check(s)" in text


def test_an_empty_history_file_gives_a_report_without_drift_plot(session, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst)
    (dst / HISTORY_NAME).write_bytes(b"")
    text = write_report(dst).read_text(encoding="utf-8")
    assert "No drift checks yet" in text and "unreadable" not in text


def test_no_calibration_is_an_error_naming_the_folder(tmp_path, capsys):
    with pytest.raises(CalibrationFileError, match=str(tmp_path)):
        write_report(tmp_path)
    assert main(["report", str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err


def test_cli_report_out(session, tmp_path, capsys):
    out = tmp_path / "sub.html"
    assert main(["report", str(session / "calibration.json"), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.stat().st_size > 10_000


# ------------------------------------------------------------------ pure helpers
@pytest.mark.parametrize("mirrored", [False, True])
def test_residual_arrows_point_where_the_displacement_goes_in_the_image(mirrored):
    t = Transform2D.from_xytheta(100, 110, 33.0, target="stage", source="pixel", scale=0.01,
                                 mirrored=mirrored)
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1000, size=(6, 2))
    r = rng.normal(0, 0.002, size=(6, 2))
    d = residuals_in_image_axes(t, uv, r)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.linalg.norm(r, axis=1) * 1000)
    # moving along d in the image moves the mapped point along r on the stage
    moved = t.apply(uv + 1e-3 * d) - t.apply(uv)
    cos = np.sum(moved * r, axis=1) / (np.linalg.norm(moved, axis=1) * np.linalg.norm(r, axis=1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)


def test_draw_detection_outlines_the_mark_where_it_is():
    from calib.render import MarkSpec, render_marks

    h = np.array([[40.0, -5.0, 300.0], [5.0, 40.0, 200.0], [0, 0, 1]])  # 2 mm mark, 20 px/mm
    r = render_marks((640, 480), [MarkSpec("tag36h11", 3, 2.0, h)], seed=0)
    m = r.marks[0]
    thumb = draw_detection(r.image, m.corners, m.center, m.center, size=200)
    assert thumb.shape == (200, 200, 3) and thumb.dtype == np.uint8
    green = (thumb[..., 1] > 150) & (thumb[..., 0] < 90) & (thumb[..., 2] < 90)
    ys, xs = np.nonzero(green)
    lo, hi = m.corners.min(axis=0), m.corners.max(axis=0)
    half = 0.5 * np.max(hi - lo) * 1.7
    x0, y0 = np.floor((lo + hi) / 2 - half)
    f = 200 / max(int(np.ceil(2 * half)), 8)
    exp_lo = (lo - [x0, y0] + 0.5) * f - 0.5
    exp_hi = (hi - [x0, y0] + 0.5) * f - 0.5
    # the outline's extent (the corner-0 circle adds a few px at one corner)
    assert abs(xs.max() - exp_hi[0]) < 3 and abs(ys.max() - exp_hi[1]) < 3
    assert xs.min() - exp_lo[0] > -7 and ys.min() - exp_lo[1] > -7


def test_draw_detection_pads_marks_at_the_image_border():
    img = np.full((100, 100), 200, np.uint8)
    c = np.array([[-10.0, -10.0], [30.0, -10.0], [30.0, 30.0], [-10.0, 30.0]])
    thumb = draw_detection(img, c, c.mean(axis=0), size=120)
    assert thumb.shape == (120, 120, 3)


# ------------------------------------------------------------------ a real browser
def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


CHROMIUM = _chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium on PATH (Debian: apt-get install chromium)")


def _run_chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    assert CHROMIUM is not None
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'chromium-profile'}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


@needs_chromium
def test_chromium_decodes_every_plot(report, tmp_path):
    path, text = report
    n_img = len(IMG_RE.findall(text))
    probe = tmp_path / "probe.html"  # a copy that writes each image's decoded size into the DOM
    js = ("<script>window.addEventListener('load',function(){document.body.setAttribute("
          "'data-imgs',Array.from(document.images).map(function(i){return i.id+':'+"
          "i.naturalWidth+'x'+i.naturalHeight}).join(' '))})</script>")
    probe.write_text(text.replace("</body>", js + "</body>"), encoding="utf-8")
    res = _run_chromium(tmp_path, "--virtual-time-budget=10000", "--dump-dom",
                        probe.as_uri())
    m = re.search(r'data-imgs="([^"]*)"', res.stdout)
    assert m, res.stderr[-2000:]
    sizes = dict(item.split(":") for item in m.group(1).split())
    assert len(sizes) == n_img
    for ident, wh in sizes.items():
        w, h = (int(v) for v in wh.split("x"))
        assert w > 0 and h > 0, ident
    assert "fig-quiver" in sizes and "fig-sigma" in sizes


@needs_chromium
def test_chromium_renders_the_page(report, tmp_path):
    path, _ = report
    shot = tmp_path / "shot.png"
    res = _run_chromium(tmp_path, f"--screenshot={shot}", "--window-size=1280,2000",
                        path.as_uri())
    assert shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2000, 1280)
    # the page is not blank: the title's dark text near the top, the plots' colours below
    assert (img[:120] < 80).any()
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    assert (hsv[..., 1] > 100).mean() > 0.01


def test_an_unwritable_output_is_an_error_naming_it(session, tmp_path, capsys):
    for out in (tmp_path / "no_such_dir" / "r.html", tmp_path):
        assert main(["report", str(session), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert str(out) in err and "Traceback" not in err


def test_a_camera_on_stage_report_speaks_of_the_head_frame(tmp_path):
    from calib.calibration import write_calibration
    from calib.observe import Observation
    from calib.solve import SolveSettings, solve

    rng = np.random.default_rng(0)
    truth = Transform2D.from_xytheta(-6.4, 5.1, 0.3, target="head", source="pixel",
                                     scale=0.01, mirrored=True)
    xs, ys = np.meshgrid(np.linspace(143, 152, 4), np.linspace(94, 101, 4))
    stage = np.column_stack([xs.ravel(), ys.ravel()])
    mark = np.array([150.0, 100.0])
    pix = truth.inverse().apply(mark - stage) + rng.normal(0, 0.02, size=stage.shape)
    obs = [Observation(i, [], pix[i], None, stage[i], stage[i], None, 200.0)
           for i in range(len(stage))]
    sol = solve(obs, SolveSettings(mode="camera_on_stage", fixed_mark_xy=tuple(mark),
                                   mark_size_mm=2.0), image_size=(1280, 1024),
                meta={"cell": {"name": "head-cam", "config_sha256": None, "config_file": None},
                      "camera": {"id": "cam", "intrinsics": None}})
    p = tmp_path / "calibration.json"
    write_calibration(p, sol.data)
    text = write_report(p).read_text(encoding="utf-8")
    assert "head_T_pixel" in text and "camera_on_stage (fixed mark at 150, 100 mm)" in text
    assert "fixed mark is in the head frame" in text and "mapped head-frame position" in text
    assert "measured stage position" not in text
    assert 'id="fig-quiver"' in text and 'id="fig-sigma"' in text
    captions = re.findall(r"<figure><figcaption>point \d+: .*?<span class=muted>(.*?)</span>"
                          r"</figcaption></figure>", text)
    assert captions and set(captions) == {"no image recorded"}
    assert 'id="thumb-' not in text


def test_a_null_in_the_simulated_truth_is_shown_as_a_dash(session, tmp_path):
    d = json.loads((session / "calibration.json").read_text())
    d["truth"]["corner_error_um"][1] = None  # NaN is written as null
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    text = write_report(p).read_text(encoding="utf-8")
    assert re.search(r"error at the field corners [\d.]+, —, [\d.]+, [\d.]+ µm \(predicted",
                     text)


@pytest.mark.parametrize("edit", [
    lambda d: d["points"][0].pop("pixel"),
    lambda d: d.update(skipped=["not an object"]),
    lambda d: d["points"][1].update(stage=[None, 1.0]),
])
def test_a_malformed_calibration_is_an_error_naming_the_file(session, tmp_path, capsys, edit):
    d = json.loads((session / "calibration.json").read_text())
    edit(d)
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    assert main(["report", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"calib report: error: {p}: ") and "Traceback" not in err


def test_the_summary_names_the_calibration_by_absolute_path(session, monkeypatch):
    monkeypatch.chdir(session.parent)
    text = write_report(session.name, session.parent / "rel.html").read_text(encoding="utf-8")
    assert (f"<td>calibration file</td><td>{html.escape(str(session / 'calibration.json'))}"
            "</td>") in text


def test_every_report_section_module_is_registered_in_page_order() -> None:
    import importlib
    import pkgutil

    import calib.report.sections as sections

    def flat(items):
        for s in items:
            yield from (flat((s.left, s.right)) if isinstance(s, sections.SideBySide) else [s])

    registered = {(f.__module__, f.__name__) for f in flat(sections.SECTIONS)}
    for info in pkgutil.iter_modules(sections.__path__):
        mod = importlib.import_module(f"calib.report.sections.{info.name}")
        for name in mod.__all__:
            assert (mod.__name__, name) in registered, f"{mod.__name__}.{name} not in SECTIONS"


def test_after_a_refit_only_this_calibration_s_checks_count_older_are_marked(session,
                                                                             tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst)
    (dst / HISTORY_NAME).unlink()
    created = calib.load(dst).created
    for i, (made, mx, ok) in enumerate([("2026-12-01T08:00:00+00:00", 0.030, False),
                                        ("2026-12-01T08:00:00+00:00", 0.025, False),
                                        (created, 0.0006, True), (created, 0.0009, True)]):
        append_history(dst / HISTORY_NAME, {
            "time": f"2026-12-14T09:00:{10 + 7 * i:02d}+00:00", "calibration_created": made,
            "max_mm": mx, "rms_mm": mx / 2, "mean_mm": [mx / 2, 0.0], "tolerance_mm": 0.01,
            "passed": ok, "points": []})
    text = write_report(dst).read_text(encoding="utf-8")
    cap = re.search(r'id="fig-history"[^>]*><figcaption>(.*?)</figcaption>', text, re.S)
    assert cap, "no drift figure"
    caption = cap.group(1)
    assert caption.startswith("2 check(s) of this calibration")
    assert "max 0.9 µm, <span class=ok>passed</span>" in caption  # the last of its own
    assert ("2 older check(s) (grey) were made against an earlier calibration (created "
            "2026-12-01T08:00:00+00:00), not this one") in caption
    # only the older checks: said so, not shown as this calibration's
    (dst / HISTORY_NAME).write_text("\n".join((dst / HISTORY_NAME).read_text().splitlines()[:2])
                                    + "\n")
    text = write_report(dst).read_text(encoding="utf-8")
    assert "No drift checks of this calibration yet" in text and "FAILED" not in text


def test_the_drift_time_axis_spans_the_checks_not_hours():
    from datetime import UTC, datetime, timedelta

    from calib.report.plots import history_time_span

    t0 = datetime(2026, 12, 14, 9, 0, 0, tzinfo=UTC)
    lo, hi = history_time_span([t0, t0 + timedelta(seconds=7), t0 + timedelta(seconds=14)])
    assert lo < t0 and hi > t0 + timedelta(seconds=14)
    assert hi - lo <= timedelta(minutes=3)
    lo, hi = history_time_span([t0])
    assert hi - lo == timedelta(minutes=2)
    lo, hi = history_time_span([t0, t0 + timedelta(days=10)])
    assert timedelta(days=10) < hi - lo < timedelta(days=12)


def test_images_named_outside_the_folder_are_never_embedded(session, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(session, dst)
    outside = tmp_path / "outside.png"
    first = sorted((dst / "images").glob("*.png"))[0]
    outside.write_bytes(first.read_bytes())  # a good image, where a report must not look
    d = json.loads((dst / "calibration.json").read_text(encoding="utf-8"))
    for p in d["points"]:
        p["images"] = ["../outside.png"]
    (dst / "calibration.json").write_text(json.dumps(d), encoding="utf-8")
    shutil.rmtree(dst / "points")  # no records: the report would detect in the image again
    text = write_report(dst).read_text(encoding="utf-8")
    assert 'id="thumb-' not in text
    assert "image not shown (../outside.png is outside the recorded folder)" in text


def test_a_rotation_centre_with_undetermined_sigma_loads_and_reports(session, tmp_path):
    # three θ points fit a circle exactly: its σ is undetermined and written as null
    d = json.loads((session / "calibration.json").read_text())
    assert d["rotation_centre"] is not None
    d["rotation_centre"]["pixel_sigma"] = [None, None]
    d["rotation_centre"]["stage_sigma"] = [None, None]
    d["rotation_centre"]["n_points"] = 3
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d))
    import calib

    rc = calib.load(p).rotation_centre
    assert np.isnan(rc.pixel_sigma).all() and np.isnan(rc.stage_sigma).all()
    assert np.isfinite(rc.stage).all()
    text = write_report(p, tmp_path / "r.html").read_text(encoding="utf-8")
    assert "Rotation centre" in text or "rotation centre" in text
