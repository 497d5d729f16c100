"""Stage driver benchmark: time per point (move + wait-for-complete + read back) and link use.

Runs a 5x5 calibration grid (2 mm pitch, feed 3000 mm/min, settle 0) on the simulated
GRBL controller in real time (time_scale=1), in-process (sim://), over a pty, and over a
pty whose output is paced like a 115200-baud UART (a status report takes ~3.9 ms on the
wire), and compares the wall time per point with the pure motion time the simulator
computed. Side by side, in the same run:

* GrblStage as it is: ``G4 P0`` after each move (GRBL answers it when the motion before it
  is complete: the arrival costs no poll), status queries at most 5 Hz (GRBL's advice);
* GrblStage detecting the arrival by polls alone (``sync_command=None``) at 5 and 10 Hz;
* GrblStage as it was before issue 18: polls every 2 ms past the predicted end, paced to
  the link (``sync_command=None, poll_rate_hz=500``);
* the obvious alternative: a loop that polls ``?`` at a fixed interval until Idle at the
  target;
* on the UART, GrblStage waking far too early (3x the acceleration, no learning), where the
  polling phase dominates.

Each row is the median of RUNS runs of the 25 points (the spread is the range of the
runs' mean overheads). "polls/pt" counts status queries per point (the last one reads the
position back), "Hz" the queries per second over the run, "max Hz" the highest rate
within one wait (1 / the shortest gap between two queries of the same point; "-" with one
query a point), "link %" the share of the wire's time taken by status reports at 115200
baud (polls x report length x 10 bits / wall time).

    python bench/bench_stage.py
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable, Iterator

import numpy as np

import drivers.sim as dsim
from drivers.grbl import GrblStage
from drivers.grbl_protocol import classify
from drivers.sim import SimController

FEED = 3000.0
LIMITS = {"x": (0.0, 300.0), "y": (0.0, 200.0), "max_feed": 6000.0}
RUNS = 5
BAUD = 115200


def grid() -> np.ndarray:
    xs, ys = np.meshgrid(100.0 + 2.0 * np.arange(5), 100.0 + 2.0 * np.arange(5))
    pts = np.column_stack([xs.ravel(), ys.ravel()])
    return pts[np.random.default_rng(0).permutation(len(pts))]


@contextlib.contextmanager
def serve(kind: str, sim: SimController) -> Iterator[str]:
    if kind == "sim://":
        dsim.register("bench", sim)
        try:
            yield "sim://bench"
        finally:
            dsim.unregister("bench")
    else:
        baud = BAUD if kind == "uart" else None
        with dsim.PtyServer(sim, baudrate=baud) as server:
            assert server.path is not None
            yield server.path


def ours(stage: GrblStage, x: float, y: float) -> None:
    stage.move_to(x, y, feed=FEED)


def fixed_poll(interval: float) -> Callable[[GrblStage, float, float], None]:
    """The obvious alternative: send, wait for ok, poll '?' every `interval` until Idle."""

    def run(stage: GrblStage, x: float, y: float) -> None:
        t = stage.transport
        t.write_line(f"G1 X{x:.4f} Y{y:.4f} F{FEED:.0f}")
        while (line := t.read_line(1.0)) != "ok":
            assert line is not None, "no ok"
        while True:
            time.sleep(interval)
            t.write_realtime(b"?")
            stage.stats["status_polls"] += 1
            while True:
                line = t.read_line(1.0)
                assert line is not None, "no status"
                r = classify(line)
                if r.kind == "status":
                    stage._last_status_line = line
                    break
            st = r.status
            assert st is not None and st.mpos is not None
            if st.state == "Idle" and abs(st.mpos[0] - x) < 0.005 and abs(st.mpos[1] - y) < 0.005:
                return

    return run


def measure_once(kind: str, fn: Callable[[GrblStage, float, float], None],
                 **options: object) -> dict:
    sim = SimController(time_scale=1.0, homing=False, axes="XYZ", home={"X": 98.0, "Y": 98.0})
    with serve(kind, sim) as url:
        stage = GrblStage(url, limits=LIMITS, banner_timeout_s=0.5, baudrate=BAUD, **options)
        with stage:
            stage.move_to(98.0, 98.0, feed=FEED)
            polls0 = stage.stats["status_polls"]
            sent: list[float] = []
            stage.transport.listeners.append(
                lambda b: sent.append(time.perf_counter()) if b == b"?" else None)
            walls, motions, gaps = [], [], []
            for x, y in grid():
                m0, t0 = sim.motion_time_s, time.perf_counter()
                n0 = len(sent)
                fn(stage, float(x), float(y))  # both end with a read-back status report
                walls.append(time.perf_counter() - t0)
                gaps += np.diff(sent[n0:]).tolist()  # between the queries of one wait
                motions.append(sim.motion_time_s - m0)
                rx, ry, _ = sim.reported_position
                assert abs(rx - x) < 0.005 and abs(ry - y) < 0.005
            polls = (stage.stats["status_polls"] - polls0) / len(walls)
            report_bytes = len(stage._last_status_line) + 2
    over = np.array(walls) - np.array(motions)
    wall = statistics.mean(walls)
    return {
        "wall_ms": 1e3 * wall,
        "motion_ms": 1e3 * statistics.mean(motions),
        "over_ms": 1e3 * float(np.mean(over)),
        "over_p95_ms": 1e3 * float(np.percentile(over, 95)),
        "polls": polls,
        "max_hz": 1.0 / min(gaps) if gaps else 0.0,
        "avg_hz": polls / wall,
        "link": polls * report_bytes * 10 / BAUD / wall,
    }


def measure(kind: str, name: str, fn: Callable[[GrblStage, float, float], None],
            **options: object) -> dict:
    runs = [measure_once(kind, fn, **options) for _ in range(RUNS)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    overs = [r["over_ms"] for r in runs]
    return {"transport": kind, "driver": name, **med,
            "over_lo": min(overs), "over_hi": max(overs)}


#: The driver's variants, side by side.
DEFAULT: dict[str, object] = {}
POLLS_5HZ = dict(sync_command=None, poll_rate_hz=5.0)
POLLS_10HZ = dict(sync_command=None, poll_rate_hz=10.0)
BEFORE = dict(sync_command=None, poll_rate_hz=500.0)  # 2 ms polls, paced: before issue 18


def main() -> None:
    rows = []
    for kind in ("sim://", "pty", "uart"):
        rows.append(measure(kind, "GrblStage: G4 P0 sync, polls <= 5 Hz", ours, **DEFAULT))
        rows.append(measure(kind, "GrblStage: polls only, 5 Hz", ours, **POLLS_5HZ))
        rows.append(measure(kind, "GrblStage: polls only, 10 Hz", ours, **POLLS_10HZ))
        rows.append(measure(kind, "before: 2 ms polls, paced", ours, **BEFORE))
        rows.append(measure(kind, "fixed 10 ms poll", fixed_poll(0.010)))
    # waking far too early (accel guessed 3x, no learning): the polling phase dominates
    early = dict(accel_mm_s2=3000.0, adapt_prediction=False)
    rows.append(measure("uart", "wakes early: G4 P0 sync, <= 5 Hz", ours, **early))
    rows.append(measure("uart", "wakes early: polls only, 5 Hz", ours, **early, **POLLS_5HZ))
    rows.append(measure("uart", "wakes early, before: 2 ms paced", ours, **early, **BEFORE))
    hdr = (f"{'transport':<9} {'driver':<36} {'wall/pt ms':>10} {'motion ms':>9} "
           f"{'overhead ms [range]':>21} {'p95 ms':>7} {'polls/pt':>8} {'Hz':>5} "
           f"{'max Hz':>6} {'link %':>6}")
    print(f"5x5 grid, 2 mm pitch, F{FEED:.0f}, accel 1000 mm/s², settle 0, time_scale 1; "
          f"median of {RUNS} runs; uart = pty paced at {BAUD} baud")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        rng = f"{r['over_ms']:.2f} [{r['over_lo']:.2f}-{r['over_hi']:.2f}]"
        max_hz = f"{r['max_hz']:.0f}" if r["max_hz"] else "-"
        print(f"{r['transport']:<9} {r['driver']:<36} {r['wall_ms']:>10.1f} "
              f"{r['motion_ms']:>9.1f} {rng:>21} {r['over_p95_ms']:>7.2f} {r['polls']:>8.1f} "
              f"{r['avg_hz']:>5.1f} {max_hz:>6} {100 * r['link']:>6.1f}")


if __name__ == "__main__":
    main()
