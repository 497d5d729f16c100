"""``projective`` [h11 … h32], h33 = 1: a homography (a tilted camera).

Hartley-normalised DLT (from 3×3 moment matrices, so 10⁶ pairs need no 2N×9
matrix), then geometric (target-space) refinement in normalised coordinates:
Levenberg–Marquardt on normal equations assembled from one 9×9 Gram matrix (one
Gauss–Newton step usually converges from the DLT), or
:func:`scipy.optimize.least_squares` when a robust ``loss`` is asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError
from calib.fit.lsq import levenberg_marquardt, refine, safe_inv_psd
from calib.fit.model import Hypothesis, Model, Solution, matrix_hypothesis
from calib.fit.moments import Moments, moments, normaliser

FloatArray = NDArray[np.float64]

# The homography's normal equations come from one 9×9 Gram matrix (proj_normal),
# cheaper than MINPACK at any N; scipy is used for it only with a robust loss.
_PROJ_LM_N = 0


def dlt_normalised(
    uv: tuple[FloatArray, FloatArray],
    xy: tuple[FloatArray, FloatArray],
    w: FloatArray | None,
    buf: FloatArray | None = None,
) -> FloatArray:
    """Homography between normalised points (coordinate rows), from 3×3 moment matrices.

    ``AᵀA`` of the DLT system is assembled from ``Σ w p̃p̃ᵀ`` scaled by 1, x, y and
    x² + y², so no 2N×9 matrix is formed. ``buf``: optional (≥15, N) work buffer.
    """
    n = uv[0].shape[0]
    buf = np.empty((15, n)) if buf is None else buf
    ph = buf[12:15]
    ph[0] = uv[0]
    ph[1] = uv[1]
    ph[2] = 1.0
    x, y = xy
    c = buf[0:12]  # p̃ scaled by w, w x, w y, w (x² + y²)
    if w is None:
        c[0:3] = ph
    else:
        np.multiply(ph, w, out=c[0:3])
    np.multiply(c[0:3], x, out=c[3:6])
    np.multiply(c[0:3], y, out=c[6:9])
    r2 = np.multiply(x, x, out=c[11])
    r2 += y * y
    np.multiply(c[0:2], r2, out=c[9:11])
    c[11] = c[2] * r2 if w is not None else r2
    mm = ph @ c.T  # (3, 12)
    m0, mu, mv, muv = mm[:, 0:3], mm[:, 3:6], mm[:, 6:9], mm[:, 9:12]
    z = np.zeros((3, 3))
    ata = np.block([[m0, z, -mu], [z, m0, -mv], [-mu, -mv, muv]])
    evals, evecs = np.linalg.eigh(ata)
    if evals[1] <= 1e-12 * max(evals[-1], 1e-300):
        raise DegenerateGeometryError(
            "the points do not determine a homography (three or more are collinear)"
        )
    return evecs[:, 0].reshape(3, 3)


def proj_normal(
    h: FloatArray,
    uv: tuple[FloatArray, FloatArray],
    xy: tuple[FloatArray, FloatArray] | None,
    w: FloatArray | None,
    buf: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray | None, float]:
    """Normal equations ``JᵀWJ``, ``JᵀWr`` and ``rᵀWr`` of a homography, from one Gram matrix.

    Avoids the (2N, 8) Jacobian: per point the x row is ``[a, 0, -x' b]`` and the
    y row ``[0, a, -y' b]`` with ``b = (u, v)/w``, ``a = (b, 1/w)``; every block
    of the normal equations is a block of ``Z W Zᵀ`` with ``Z = [a; x'b; y'b; rx; ry]``.
    ``uv`` and ``xy`` are contiguous coordinate rows; ``buf`` an optional (≥11, N)
    work buffer (fresh 10⁶-element arrays cost more in page faults than in flops).
    """
    u, v = uv
    n = u.shape[0]
    z = np.empty((11, n)) if buf is None else buf[:11]
    np.multiply(u, h[6], out=z[2])
    z[2] += v * h[7] if buf is None else np.multiply(v, h[7], out=z[9])
    z[2] += 1.0
    np.reciprocal(z[2], out=z[2])
    np.multiply(u, z[2], out=z[0])
    np.multiply(v, z[2], out=z[1])
    xs, ys = z[9], z[10]
    np.dot(h[0:3], z[0:3], out=xs)
    np.dot(h[3:6], z[0:3], out=ys)
    np.multiply(z[0], xs, out=z[3])
    np.multiply(z[1], xs, out=z[4])
    np.multiply(z[0], ys, out=z[5])
    np.multiply(z[1], ys, out=z[6])
    ncol = 7
    if xy is not None:
        np.subtract(xs, xy[0], out=z[7])
        np.subtract(ys, xy[1], out=z[8])
        ncol = 9
    zz = z[:ncol]
    g = zz @ zz.T if w is None else (zz * w) @ zz.T
    jtj = np.zeros((8, 8))
    jtj[0:3, 0:3] = g[0:3, 0:3]
    jtj[3:6, 3:6] = g[0:3, 0:3]
    jtj[0:3, 6:8] = -g[0:3, 3:5]
    jtj[3:6, 6:8] = -g[0:3, 5:7]
    jtj[6:8, 6:8] = g[3:5, 3:5] + g[5:7, 5:7]
    jtj[6:8, 0:6] = jtj[0:6, 6:8].T
    if xy is None:
        return jtj, None, math.nan
    jtr = np.empty(8)
    jtr[0:3] = g[0:3, 7]
    jtr[3:6] = g[0:3, 8]
    jtr[6:8] = -(g[3:5, 7] + g[5:7, 8])
    return jtj, jtr, float(g[7, 7] + g[8, 8])


@dataclass(frozen=True)
class Projective(Model):
    name = "projective"
    param_names = ("h11", "h12", "h13", "h21", "h22", "h23", "h31", "h32")
    param_units = ("{t}/{s}", "{t}/{s}", "{t}", "{t}/{s}", "{t}/{s}", "{t}", "1/{s}", "1/{s}")
    min_pairs = 4
    summary_native = True
    plane_projective = True
    reason = "projective: tilt is significant"

    def matrix(self, p: FloatArray) -> FloatArray:
        return np.append(p, 1.0).reshape(3, 3)

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        u, v = src[:, 0], src[:, 1]
        h = p
        jac = np.zeros((8, 2, src.shape[0]))
        iw = 1.0 / (h[6] * u + h[7] * v + 1.0)
        xs = (h[0] * u + h[1] * v + h[2]) * iw
        ys = (h[3] * u + h[4] * v + h[5]) * iw
        ui, vi = u * iw, v * iw
        jac[0, 0] = ui
        jac[1, 0] = vi
        jac[2, 0] = iw
        jac[3, 1] = ui
        jac[4, 1] = vi
        jac[5, 1] = iw
        jac[6, 0] = -xs * ui
        jac[7, 0] = -xs * vi
        jac[6, 1] = -ys * ui
        jac[7, 1] = -ys * vi
        return np.moveaxis(jac, (0, 1, 2), (2, 1, 0))

    def solve(self, src: FloatArray, dst: FloatArray, w: FloatArray | None,
              mo: Moments) -> Solution:
        """The normalised DLT (a start; :meth:`refine` always follows)."""
        ts = normaliser(mo.pbar, mo.spp, mo.wsum)
        td = normaliser(mo.qbar, mo.sqq, mo.wsum)
        n = src.shape[0]
        buf = np.empty((19, n))  # rows 15-18: normalised u, v, x, y
        for row, pts, c, sc in ((15, src, mo.pbar, ts), (17, dst, mo.qbar, td)):
            for k in (0, 1):
                np.subtract(pts[:, k], c[k], out=buf[row + k])
                buf[row + k] *= sc[0, 0]
        uv = (buf[15], buf[16])
        xy = (buf[17], buf[18])
        hn = dlt_normalised(uv, xy, w, buf)
        if abs(hn[2, 2]) < 1e-12 * np.abs(hn).max():
            raise DegenerateGeometryError("homography maps the source centroid to infinity")
        hn = hn / hn[2, 2]
        extra = {"ts": ts, "td": td, "buf": buf, "hn": hn}
        return Solution(hn.ravel()[:8], self, 0.0, mo=mo, extra=extra)

    def refine(self, sol: Solution, src: FloatArray, dst: FloatArray, w: FloatArray | None,
               loss: str, f_scale: float) -> Solution:
        """Geometric refinement in normalised coordinates (from a :meth:`solve` start)."""
        if "buf" not in sol.extra:  # a start from elsewhere: the generic refinement
            return super().refine(sol, src, dst, w, loss, f_scale)
        ts, td, buf, hn = (sol.extra[k] for k in ("ts", "td", "buf", "hn"))
        n = src.shape[0]
        uv = (buf[15], buf[16])
        xy = (buf[17], buf[18])
        cov_unscaled = None
        if loss == "linear" and n > _PROJ_LM_N:
            info: dict[str, Any] = {}
            pn = levenberg_marquardt(
                lambda p: proj_normal(p, uv, xy, w, buf), hn.ravel()[:8], info=info
            )
        else:
            sn = np.column_stack(uv)
            dn = np.column_stack(xy)
            # residuals are in normalised target units there: scale the loss's f_scale too
            pn = refine(self, hn.ravel()[:8], sn, dn, w, loss, f_scale * td[0, 0])
        tdi = np.linalg.inv(td)
        hp = tdi @ self.matrix(pn) @ ts
        h = hp / hp[2, 2]
        if loss == "linear" and n > _PROJ_LM_N:
            # (JᵀWJ)⁻¹ in raw parameters from the normalised one, by the chain rule:
            # vec(H') = (Td⁻¹ ⊗ Tsᵀ) vec(Hn), h = H'/H'₃₃; normalised residuals are
            # s_t × raw ones, so (JₙᵀJₙ)⁻¹ scales by s_t² to raw units.
            g_full = (np.eye(9) - np.outer(h.ravel(), np.eye(9)[8])) / hp[2, 2] @ np.kron(tdi, ts.T)
            g = g_full[:8, :8]
            cov_unscaled = g @ safe_inv_psd(info["jtj"]) @ g.T * td[0, 0] ** 2
        return Solution(h.ravel()[:8], self, 0.0, mo=sol.mo, cov_unscaled=cov_unscaled,
                        extra={"buf": buf})

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        try:
            mo = moments(src, dst, None)
            ts = normaliser(mo.pbar, mo.spp, mo.wsum)
            td = normaliser(mo.qbar, mo.sqq, mo.wsum)
            sn = ((src - mo.pbar) * ts[0, 0]).T
            dn = ((dst - mo.qbar) * td[0, 0]).T
            hn = dlt_normalised((sn[0], sn[1]), (dn[0], dn[1]), None)
            h = np.linalg.solve(td, hn @ ts)
        except (DegenerateGeometryError, np.linalg.LinAlgError):
            return None
        if abs(h[2, 2]) < 1e-12 * np.abs(h).max():
            return None
        return matrix_hypothesis(h / h[2, 2])

    def normal_matrix(self, sol: Solution, src: FloatArray,
                      w: FloatArray | None) -> FloatArray | None:
        buf = sol.extra.get("buf")
        if buf is not None and buf.shape[1] == src.shape[0]:
            buf[15] = src[:, 0]
            buf[16] = src[:, 1]
            return proj_normal(sol.p, (buf[15], buf[16]), None, w, buf)[0]
        return proj_normal(sol.p, (src[:, 0].copy(), src[:, 1].copy()), None, w)[0]


__all__ = ["Projective", "dlt_normalised", "proj_normal"]
