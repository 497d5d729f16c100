"""The live view of a session: progress, the running fit, outliers flagged as they come."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib import mount as _mount
from calib.config import Config
from calib.errors import CalibError
from calib.plan import PlannedPoint
from calib.recording import PointRecord
from calib.solve import THETA_ZERO_TOL_DEG

__all__ = ["RunningFit", "View"]

FloatArray = NDArray[np.float64]


class RunningFit:
    """The fit over the points so far, to flag outliers as they come, in the model the
    final fit will use: the configured one, or in ``auto`` the similarity or (with the
    image size known and enough points) the lens similarity, whichever has the lower BIC,
    so that the running RMS is the final residual's (a plane fit of a lens cell's points
    shows the lens as residual). Backlash points (approached the other way on purpose)
    are not fitted."""

    def __init__(self, cfg: Config) -> None:
        self.mode = cfg.mount.mode
        self.mark = tuple(cfg.mount.fixed_mark_xy)
        self.mirror = cfg.fit.mirror
        self.thr = cfg.fit.ransac_mm
        self.model = cfg.fit.model
        cam = cfg.camera
        self.size: tuple[int, int] | None = (
            (cfg.sim.width, cfg.sim.height) if cam.source == "sim" and cfg.sim is not None
            else (cam.width, cam.height) if cam.width and cam.height else None)
        if cam.intrinsics:  # the detections are undistorted already: a plane model
            self.size = None
        self.pix: list[FloatArray] = []
        self.stage: list[FloatArray] = []

    def _models(self, n: int) -> list[str]:
        from calib.fit import MIN_PAIRS, get_model
        from calib.fit.models.lens import LensModel

        if self.model != "auto":
            lens = isinstance(get_model(self.model), LensModel)
            ok = n >= MIN_PAIRS[self.model] + 3 and (self.size is not None or not lens)
            return [self.model] if ok else ["similarity"]
        out = ["similarity"]
        if self.size is not None and n >= MIN_PAIRS["lens_similarity"] + 4:
            out.append("lens_similarity")
        return out

    def add(self, r: PointRecord) -> tuple[float | None, float | None]:
        """Add a point; return (rms of the running fit, this point's residual if outlier)."""
        import math

        from calib.fit import fit
        from calib.solve import _model_spec

        th = r.readback.get("theta")
        if not r.ok or (th is not None and abs(th) > THETA_ZERO_TOL_DEG) or \
                r.kind == "backlash":
            return None, None
        self.pix.append(np.asarray(r.center, dtype=float))
        self.stage.append(np.array([r.readback["x"], r.readback["y"]], dtype=float))
        if len(self.pix) < 5:
            return None, None
        src = np.array(self.pix)
        tgt = _mount.fit_targets(self.mode, np.array(self.stage), self.mark)
        best, best_bic = None, math.inf
        for name in self._models(len(src)):
            try:
                res = fit(src, tgt, _model_spec(name, self.size), mirror=self.mirror,
                          ransac=self.thr)
            except CalibError:
                continue
            inl = np.asarray(res.inliers, dtype=bool)
            nobs = 2 * int(inl.sum())
            rss = float(np.sum(np.asarray(res.residual_norms)[inl] ** 2))
            bic = nobs * math.log(max(rss, 1e-30) / nobs) + len(res.param_names) * math.log(nobs)
            if bic < best_bic:
                best, best_bic = res, bic
        if best is None:
            return None, None
        out = float(best.residual_norms[-1]) if not best.inliers[-1] else None
        return float(best.rms), out


class View:
    """Live progress with rich (no-op without a console)."""

    def __init__(self, console: Any, total: int, *, title: str = "calib session") -> None:
        self.console = console
        self.title = title
        self.total = total
        self.progress: Any = None
        self.task: Any = None
        self.rms: float | None = None

    def start(self, done: int, *, resumed: bool, folder: Path) -> None:
        if self.console is None:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        verb = "resuming" if resumed else "recording"
        self.console.print(f"[bold]{self.title}[/] {verb} into [cyan]{folder}[/]")
        self.progress = Progress(
            TextColumn("[progress.description]{task.description}"), BarColumn(),
            MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[info]}"),
            console=self.console, transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task("points", total=self.total, completed=done, info="")

    def moving(self, p: PlannedPoint) -> None:
        if self.progress is None:
            return
        th = "" if p.theta is None else f" θ {p.theta:+.1f}°"
        self.progress.update(self.task, description=f"point {p.index + 1:>3} "
                             f"({p.x:.2f}, {p.y:.2f}){th}")

    def point_done(self, r: PointRecord, rms: float | None, outlier: float | None,
                   done: int) -> None:
        if rms is not None:
            self.rms = rms
        if self.progress is None:
            return
        info = "" if self.rms is None else f"running rms {self.rms * 1000:.2f} µm"
        self.progress.update(self.task, completed=done, info=info)
        if not r.ok:
            from calib.observe import reason_text

            errs = "; ".join(reason_text(f.error or "") for f in r.frames if not f.ok)[:160]
            self.progress.console.print(f"[yellow]warning:[/] point {r.index}: no mark ({errs})")
        elif outlier is not None:
            self.progress.console.print(
                f"[bold yellow]warning:[/] point {r.index} at ({r.commanded['x']:.3f}, "
                f"{r.commanded['y']:.3f}) is an outlier: {outlier * 1000:.1f} µm off the "
                "running fit"
            )

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None
