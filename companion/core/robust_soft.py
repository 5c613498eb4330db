"""Design a of the robust learners (companion/core/robust.py): the analytic centre of Omega_k where
each cut may be violated at a price, an L1-penalised slack s_i with weight lam * trust_i:
    min_theta  -sum_box log(margin) + sum_i min_{s_i >= 0} [-log(m_i(theta) + s_i) + lam w_i s_i],
whose inner minimum is -log m_i for m_i >= delta_i = 1 / (lam w_i) and continues linearly below
(a log barrier that turns into an exact L1 penalty). Newton's method from Omega_0's centre. Kept
for research (`--learner soft-centre`); measured in docs/experiments/2026-12-23-robust-learners.md.
"""
from __future__ import annotations

import math

import numpy as np

from companion.core.cost import CostFamily
from companion.core.hyperplane import Hyperplane
from companion.core.learner import MAX_EFFORT_COSINE
from companion.core.robust_base import LAPSE, _RobustBase

SOFT_DELTA = 0.05  # margin (unit coordinates) where a fully trusted cut's barrier turns linear


class SoftCentreLearner(_RobustBase):
    """Design a: analytic centre with L1-penalised slacks (a log barrier that turns linear)."""

    def __init__(self, family: CostFamily, max_effort_cosine: float = MAX_EFFORT_COSINE, base_lapse: float = LAPSE,
                 delta: float = SOFT_DELTA):
        super().__init__(family, max_effort_cosine, base_lapse)
        self.delta = float(delta)
        self.reset()

    def reset(self) -> None:
        self._truncate(0)
        self._z = 0.5 * self._zhi
        self._hess = np.diag(8.0 / self._zhi ** 2)
        self._width = np.zeros(0)

    def _append(self, cuts):
        # each cut's scale: the width of the Dikin ellipsoid along its normal when it was made
        hinv = np.linalg.inv(self._hess)
        super()._append(cuts)
        n = self._unit_n[len(self._width):]
        self._width = np.append(self._width, np.sqrt(np.einsum("ij,jk,ik->i", n, hinv, n)))

    def _truncate(self, m):
        super()._truncate(m)
        if hasattr(self, "_width"):
            self._width = self._width[:m]

    def _deltas(self) -> np.ndarray:
        # delta_i = 1 / (lam w_i) with w_i = (1 - eps_i) / (1 - LAPSE), relative to the cut's width
        return self.delta * self._width * (1.0 - self.base_lapse) / np.exp(self._log_in)

    def _objective(self, z: np.ndarray, delta: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        zhi = self._zhi
        if np.any(z <= 0.0) or np.any(z >= zhi):
            return math.inf, None, None
        f = -float(np.sum(np.log(z) + np.log(zhi - z)))
        g = -1.0 / z + 1.0 / (zhi - z)
        hess = np.diag(1.0 / z ** 2 + 1.0 / (zhi - z) ** 2)
        if len(self.cuts):
            m = self._unit_c - self._unit_n @ z
            soft = m < delta
            mm = np.where(soft, delta, m)
            f += float(np.sum(np.where(soft, -np.log(delta) + 1.0 - m / delta, -np.log(mm))))
            dpsi = np.where(soft, -1.0 / delta, -1.0 / mm)
            d2psi = np.where(soft, 0.0, 1.0 / mm ** 2)
            g = g - self._unit_n.T @ dpsi
            hess = hess + (self._unit_n.T * d2psi) @ self._unit_n
        return f, g, hess

    def _update(self, n_new: int) -> None:
        """Newton from Omega_0's centre (so theta_k depends on the cuts only)."""
        delta = self._deltas()
        z = 0.5 * self._zhi
        f, g, hess = self._objective(z, delta)
        for _ in range(100):
            step = np.linalg.solve(hess, -g)
            decrement = float(-g @ step)
            if decrement < 1e-14:
                break
            t = 1.0
            while True:
                z_new = z + t * step
                f_new, g_new, h_new = self._objective(z_new, delta)
                if f_new <= f - 0.25 * t * decrement or t < 1e-12:
                    break
                t *= 0.5
            if not math.isfinite(f_new):
                break
            z, f, g, hess = z_new, f_new, g_new, h_new
        self._z, self._hess = z, hess

    def _centre_z(self) -> np.ndarray:
        return self._z

    def _shape_z(self) -> np.ndarray:
        w, v = np.linalg.eigh(self._hess)  # the Dikin ellipsoid {(z - z*)^T H (z - z*) <= 1}
        return (v / np.sqrt(w)) @ v.T

    def undo(self) -> Hyperplane | None:
        if not self.cuts:
            return None
        last = self.cuts[-1]
        self._truncate(len(self.cuts) - 1)
        if self.cuts:
            self._update(0)
        else:
            self.reset()
        return last
