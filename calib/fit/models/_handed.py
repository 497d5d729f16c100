"""What the handed models share: ``A = R(θ)·diag(λx, λy)·M`` with a handedness, and the
weighted Procrustes closed form of the rigid family (rigid, rigid_scale, similarity)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.fit.model import Hypothesis, Model, Solution, matrix_hypothesis
from calib.fit.moments import Moments, moments

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class HandedModel(Model):
    """[x, y, θ, (λ…)] with ``A = R(θ)·diag(λx, λy)·M``, ``M = diag(1, -1)`` if mirrored."""

    handed = True
    mirrored: bool = False

    def scales(self, p: FloatArray) -> tuple[float, float]:
        """(λx, λy) from the parameter vector."""
        raise NotImplementedError

    def matrix(self, p: FloatArray) -> FloatArray:
        x, y, th = p[0], p[1], p[2]
        lx, ly = self.scales(p)
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if self.mirrored else 1.0
        return np.array([[c * lx, -s * ly * my, x], [s * lx, c * ly * my, y], [0.0, 0.0, 1.0]])

    def _scale_columns(self, jac: FloatArray, c: float, s: float, my: float,
                       u: FloatArray, v: FloatArray) -> None:
        """Fill the Jacobian rows of the scale parameters (if any)."""

    def jac_cols(self, p: FloatArray, pts: FloatArray) -> FloatArray:
        """∂T(pts)/∂p laid out as (k, 2, N)."""
        n = pts.shape[0]
        jac = np.zeros((self.k, 2, n))
        u, v = pts[:, 0], pts[:, 1]
        th = p[2]
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if self.mirrored else 1.0
        lx, ly = self.scales(p)
        a = lx * u
        b = (ly * my) * v
        jac[0, 0] = 1.0
        jac[1, 1] = 1.0
        # mapped - t = R (a, b); its derivative in θ is R (a, b) turned by 90°
        jac[2, 0] = -(s * a + c * b)
        jac[2, 1] = c * a - s * b
        self._scale_columns(jac, c, s, my, u, v)
        return jac

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        return np.moveaxis(self.jac_cols(p, src), (0, 1, 2), (2, 1, 0))


@dataclass(frozen=True)
class ProcrustesModel(HandedModel):
    """The rigid family: weighted Umeyama/Procrustes closed form, λ free or fixed."""

    sample_handed = True
    needs_area = False

    def known_scale(self) -> float | None:
        """λ when it is not estimated (None: estimated, similarity)."""
        return None

    def procrustes(self, mo: Moments) -> tuple[FloatArray, float]:
        """Closed-form parameters and the weighted SSE for this handedness."""
        c = mo.cross
        if self.mirrored:
            a = c[0, 0] - c[1, 1]
            b = c[0, 1] + c[1, 0]
        else:
            a = c[0, 0] + c[1, 1]
            b = c[0, 1] - c[1, 0]
        th = math.atan2(b, a)
        rho = math.hypot(a, b)
        known = self.known_scale()
        lam = rho / mo.spp if known is None else known
        sse = max(mo.sqq - 2.0 * lam * rho + lam * lam * mo.spp, 0.0)
        ct, st = math.cos(th), math.sin(th)
        my = -1.0 if self.mirrored else 1.0
        pu, pv = mo.pbar[0], my * mo.pbar[1]
        tx = mo.qbar[0] - lam * (ct * pu - st * pv)
        ty = mo.qbar[1] - lam * (st * pu + ct * pv)
        p = [tx, ty, th] + ([lam] if known is None else [])
        return np.array(p), sse

    def solve(self, src: FloatArray, dst: FloatArray, w: FloatArray | None,
              mo: Moments) -> Solution:
        p, sse = self.procrustes(mo)
        return Solution(p, self, sse, closed=True)

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        mo = moments(src, dst, None)
        if mo.spp <= 1e-18 * (1.0 + max(abs(mo.pbar[0]), abs(mo.pbar[1]))) ** 2:
            return None
        p, _ = self.procrustes(mo)
        if self.known_scale() is None and not p[3] > 0:
            return None
        return matrix_hypothesis(self.matrix(p))

    def normal_matrix(self, sol: Solution, src: FloatArray,
                      w: FloatArray | None) -> FloatArray | None:
        """``JᵀWJ`` from the moments: columns e1, e2, λ J R M p, (R M p)."""
        if sol.mo is None:
            return None
        raw = sol.mo.source_raw()  # Σ w (1, u, v)(1, u, v)ᵀ
        th = sol.p[2]
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if self.mirrored else 1.0
        sp = raw[0, 1:]
        us = np.array([c * sp[0] - s * my * sp[1], s * sp[0] + c * my * sp[1]])  # R M Σwp
        spp_raw = float(raw[1, 1] + raw[2, 2])
        known = self.known_scale()
        lam = sol.p[3] if known is None else float(known)
        k = self.k
        jtj = np.zeros((k, k))
        jtj[0, 0] = jtj[1, 1] = raw[0, 0]
        jtj[0:2, 2] = jtj[2, 0:2] = lam * np.array([-us[1], us[0]])
        jtj[2, 2] = lam * lam * spp_raw
        if k == 4:
            jtj[0:2, 3] = jtj[3, 0:2] = us
            jtj[3, 3] = spp_raw
        return jtj

    def loo_closed(self, src: FloatArray, dst: FloatArray,
                   w: FloatArray | None) -> FloatArray | None:
        """Exact leave-one-out errors of the closed form by down-dating its sums, (n,)."""
        n = src.shape[0]
        ww = np.ones(n) if w is None else w
        # shift to the full centroid for numerical safety
        c_p = (ww @ src) / ww.sum()
        c_q = (ww @ dst) / ww.sum()
        p = src - c_p
        q = dst - c_q
        if self.mirrored:
            p = p * np.array([1.0, -1.0])
        wp = p * ww[:, None]
        sw = ww.sum() - ww  # (n,)
        sp = wp.sum(axis=0) - wp  # (n, 2)
        sq = (q * ww[:, None]).sum(axis=0) - q * ww[:, None]
        cxx = (wp[:, 0] @ q[:, 0]) - wp[:, 0] * q[:, 0]
        cyy = (wp[:, 1] @ q[:, 1]) - wp[:, 1] * q[:, 1]
        cxy = (wp[:, 0] @ q[:, 1]) - wp[:, 0] * q[:, 1]
        cyx = (wp[:, 1] @ q[:, 0]) - wp[:, 1] * q[:, 0]
        spp = float(np.einsum("ij,ij->", wp, p)) - np.einsum("ij,ij->i", wp, p)
        known = self.known_scale()
        with np.errstate(invalid="ignore", divide="ignore"):
            pb, qb = sp / sw[:, None], sq / sw[:, None]
            # centre the down-dated sums
            cxx = cxx - sw * pb[:, 0] * qb[:, 0]
            cyy = cyy - sw * pb[:, 1] * qb[:, 1]
            cxy = cxy - sw * pb[:, 0] * qb[:, 1]
            cyx = cyx - sw * pb[:, 1] * qb[:, 0]
            spp = spp - sw * np.einsum("ij,ij->i", pb, pb)
            a = cxx + cyy
            b = cxy - cyx
            th = np.arctan2(b, a)
            lam = np.hypot(a, b) / spp if known is None else np.full(n, float(known))
            ct, st = np.cos(th), np.sin(th)
            dx, dy = p[:, 0] - pb[:, 0], p[:, 1] - pb[:, 1]
            px = qb[:, 0] + lam * (ct * dx - st * dy)
            py = qb[:, 1] + lam * (st * dx + ct * dy)
            err = np.hypot(q[:, 0] - px, q[:, 1] - py)
        err[~(spp > 0) | ~(sw > 0)] = np.nan
        return err
