"""The frame graph: lookups by frame name, provenance, and loop closure."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib import (
    DisconnectedFramesError,
    FrameError,
    FrameGraph,
    Points,
    Transform2D,
    UnknownFrameError,
)


def _cell() -> FrameGraph:
    g = FrameGraph()
    g.add(
        Transform2D.from_xytheta(100, 50, 90, target="stage", source="pixel", scale=0.02,
                                 mirrored=True),
        provenance="calibration.json",
    )
    g.add(Transform2D.from_xytheta(-30, 5, 0, target="stage", source="nozzle"), provenance="user")
    g.add(Transform2D.from_xytheta(200, 150, 1.5, target="stage", source="board"),
          provenance="fiducials")
    return g


def test_get_composes_the_path_with_inverses():
    g = _cell()
    nozzle_T_pixel = g.get("nozzle", "pixel")
    assert (nozzle_T_pixel.target, nozzle_T_pixel.source) == ("nozzle", "pixel")
    expected = g.get("stage", "nozzle").inverse() @ g.get("stage", "pixel")
    assert nozzle_T_pixel.allclose(expected)
    assert g.path("board", "pixel") == ["board", "stage", "pixel"]


def test_get_same_frame_is_identity_and_points_follow():
    g = _cell()
    assert np.allclose(g.get("board", "board").matrix, np.eye(3))
    p = g.get("board", "pixel") @ Points([[10.0, 20.0]], "pixel")
    assert p.frame == "board"


def test_unknown_frame_lists_the_known_ones():
    with pytest.raises(UnknownFrameError, match=r"unknown frame 'feeder'.*board, nozzle"):
        _cell().get("feeder", "pixel")


def test_disconnected_frames_raise():
    g = _cell()
    g.add(Transform2D.identity("feeder", "tray"))
    with pytest.raises(DisconnectedFramesError, match="'feeder' and 'pixel'"):
        g.get("feeder", "pixel")


def test_duplicate_edge_is_refused_unless_replaced_and_provenance_is_kept():
    g = _cell()
    new = Transform2D.from_xytheta(0, 0, 0, target="pixel", source="stage")
    with pytest.raises(FrameError, match="already joined.*calibration.json"):
        g.add(new)
    g.add(new, provenance="recalibration", replace=True)
    assert g.provenance("stage", "pixel") == "recalibration"
    assert g.get("pixel", "stage").allclose(new)


def test_self_edge_and_missing_edge_removal_raise():
    g = FrameGraph()
    with pytest.raises(FrameError, match="two different frames"):
        g.add(Transform2D.identity("a"))
    with pytest.raises(FrameError, match="no edge"):
        g.remove("a", "b")


def test_tree_has_no_loops_to_report():
    assert _cell().check_consistency() == []


def test_consistent_loop_closes_to_zero_and_inconsistent_loop_reports_error():
    g = _cell()
    board_T_nozzle = g.get("board", "nozzle")
    g.add(board_T_nozzle, provenance="measured")
    (loop,) = g.check_consistency()
    assert loop.translation < 1e-9 and abs(loop.rotation_deg) < 1e-9
    assert loop.cycle[0] == loop.cycle[-1]

    g.add(
        Transform2D.from_matrix(
            board_T_nozzle.matrix @ Transform2D.from_xytheta(0.01, 0, 0.1, target="x",
                                                             source="y").matrix,
            target="board", source="nozzle"),
        provenance="measured again", replace=True)
    (loop,) = g.check_consistency()
    assert loop.translation > 0.005
    # the cycle stage -> board -> nozzle -> stage is S·B·D·B⁻¹·S⁻¹: D's rotation, signed
    assert loop.cycle == ("stage", "board", "nozzle", "stage")
    assert loop.rotation_deg == pytest.approx(0.1, abs=1e-9)


@pytest.mark.parametrize("theta", [0.1, -0.25, 3.0])
def test_loop_closure_rotation_has_the_sign_of_the_cycle_transform(theta):
    g = _cell()
    board_T_nozzle = g.get("board", "nozzle")
    bad = board_T_nozzle.matrix @ Transform2D.from_xytheta(0, 0, theta, target="x",
                                                           source="y").matrix
    g.add(Transform2D.from_matrix(bad, target="board", source="nozzle"), provenance="m")
    (loop,) = g.check_consistency()
    steps = [g.get(a, b) for a, b in zip(loop.cycle, loop.cycle[1:], strict=False)]
    cycle_T = steps[0] @ steps[1] @ steps[2]
    assert loop.rotation_deg == pytest.approx(cycle_T.theta_deg, abs=1e-9)
    expected = theta if loop.cycle[1] == "board" else -theta  # the other way round: inverse
    assert loop.rotation_deg == pytest.approx(expected, abs=1e-9)


@given(st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-179, 179)),
                min_size=2, max_size=6))
def test_chain_lookup_equals_explicit_composition(poses):
    g = FrameGraph()
    names = [f"f{i}" for i in range(len(poses) + 1)]
    ts = [Transform2D.from_xytheta(x, y, th, target=names[i], source=names[i + 1])
          for i, (x, y, th) in enumerate(poses)]
    for t in ts[::-1]:
        g.add(t)
    expected = ts[0]
    for t in ts[1:]:
        expected = expected @ t
    got = g.get(names[0], names[-1])
    np.testing.assert_allclose(got.matrix, expected.matrix, atol=1e-9)
    np.testing.assert_allclose(g.get(names[-1], names[0]).matrix, expected.inverse().matrix,
                               atol=1e-8)
