"""Robust learners over the weight space: a wrong correction does not remove theta* for good.

The cutting-plane learner (companion/learner.py) intersects Omega_k with every cut; one wrong
cut through theta_k leaves a smaller set without theta*, and the set almost never becomes empty
to say so (every later cut also passes through the current centre). The learners here keep
every cut as evidence that can be outweighed, with the same interface as `Learner` (flight cuts
in, and `silent_flight` for a failed flight without one; `theta`, `volume`, `ellipsoid`, `cuts`,
`undo`, `reset`, `restore`), each theta_k a deterministic function of the cuts (their grouping
into flights, and the silent flights since the last), so a restart that restores the journal's
cuts gets theta_k to the bit. What they share is in companion/core/robust_base.py.

Each cut carries a trust in [0, 1] (`Hyperplane.trust`, the correction filter's probability that
the press was meant): its lapse, the probability that its half-space is wrong, is
eps_i = 1 - (1 - LAPSE) * trust_i, clipped to [LAPSE, 0.5]; a press at p = 0.55 is close to a coin
flip, one at p = 0.99 close to the base lapse.

The designs (measured in docs/experiments/2026-12-23-robust-learners.md; `make_learner("robust")`
is the particle posterior with the scale-free prior, see `ParticleLearner`):

- `ParticleLearner` (design b): a posterior over theta with a prior on Omega_0 (uniform, or
  scale-free for `robust`) and each cut's likelihood 1 - eps_i where its half-space holds and
  eps_i where it does not; theta_k is the posterior mean (median for `robust`). The posterior is carried by a particle cloud, updated per flight by
  sequential Monte Carlo: reweight by the new cuts' likelihood, systematic resampling, and
  random-walk Metropolis moves that leave the whole posterior invariant (proposal covariance
  from the cloud). This is probabilistic bisection (Waeber, Frazier, Henderson 2013) in r
  dimensions: a cut through the mean moves the mass on its wrong side by the factor
  eps / (1 - eps) instead of deleting it, the down-weighting of Paes Leme, Podimata, Schneider's
  corruption-robust contextual search (arXiv 2206.07528), where each corruption costs O(1)
  rounds; the filter-resample-jitter ensemble is that of Xie et al.'s hypothesis-space batch
  cutting (arXiv 2502.02921); the trust scaling is Bajcsy et al. / Bobu et al.'s (CoRL 2017 /
  2018) weighting of a correction by the probability that it is relevant.
- `SoftCentreLearner` (design a, companion/core/robust_soft.py): the analytic centre of Omega_k
  with L1-penalised slacks.

Both work in z = (theta - lo) / s with one scale s (Omega_0's widest side) for every axis, so that
Omega_0 keeps its shape: a thin side (the effort weight, 0-0.5 against +-8) stays thin and is
hardly moved, as the maximum-volume ellipsoid of the cutting plane hardly moves it (measured: in
per-axis unit coordinates both designs moved the effort weight and learnt far slower). Only numpy (and companion's math modules).
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import numpy as np

from companion.core.cost import CostFamily
from companion.core.hyperplane import Hyperplane
from companion.core.learner import MAX_EFFORT_COSINE, Learner
from companion.core.mve import Ellipsoid, MVEError, mve
from companion.core.robust_base import LAPSE, _RobustBase

N_PARTICLES = 2000
MOVE_SWEEPS = 12  # Metropolis sweeps per flight update
SCALE_FLOOR = 0.01  # the scale-free prior's floor: |theta_i| below it counts as zero (theta units)
ROBUST_LAPSE, ROBUST_PARTICLES, ROBUST_SWEEPS = 0.1, 1000, 8  # `robust` (make_learner)

LEARNERS = ("cutting-plane", "robust", "override", "consensus", "particles", "soft-centre", "evidence")
DEFAULT_LEARNER = "robust"  # the design that won on the population (docs/decisions.md, "The robust learner")


class ParticleLearner(_RobustBase):
    """Design b: posterior mean (or coordinate-wise median) of theta under lapse likelihoods, by
    sequential Monte Carlo.

    The prior is uniform on Omega_0, or with prior="scale-free" uniform in log|theta_i| for each
    state weight whose scale is unknown: a box symmetric about 0 (sign unknown too) or one from 0
    (the 7-D quadratic weights); density proportional to 1 / (|theta_i| + SCALE_FLOOR), the
    scale-invariant prior of a scale parameter (Jeffreys 1946). The effort weight stays uniform. A box
    of +-8 says "some weight up to 8"; a uniform prior on it also says |theta_i| > 0.08 with
    probability 0.99, which no one meant: the 4-D task's success set lies at |theta_3| ~ 0.03.
    Under it the median bisects log|theta_i|: a small theta* is reached in a few flights, not
    in the ten halvings of a 16-wide box.

    With explore=True a whole failed flight without an applied cut (`silent_flight`) makes theta
    another summary of the same posterior: the mean after the first, then a particle drawn by a
    seed from the cut history and the count (Thompson sampling). Flying theta_k again would give
    the same plan and the same silence to the flight limit. A silence is not a cut: the posterior
    stays, and the next cut returns theta to the estimator.

    With unit_effort=True the effort weight is held at Omega_0's centre: it is the cost's unit.
    The planner's optimum is the same for theta and c * theta (c > 0) wherever the region and
    velocity penalties, the only terms of fixed weight, are inactive, so the scale of theta is
    nearly a gauge (a session cut's normal is at median |cos| 0.07 to theta_k) and a posterior over
    all r weights spends mass and cuts on it (the late operator's cuts drove the effort weight to
    its box face). On the slice the state weights are learnt in units of the effort weight."""

    def __init__(self, family: CostFamily, max_effort_cosine: float = MAX_EFFORT_COSINE, base_lapse: float = LAPSE,
                 n_particles: int = N_PARTICLES, move_sweeps: int = MOVE_SWEEPS, estimator: str = "mean",
                 prior: str = "uniform", scale_floor: float = SCALE_FLOOR, explore: bool = False,
                 unit_effort: bool = False):
        super().__init__(family, max_effort_cosine, base_lapse)
        self.explore = bool(explore)
        self._fixed = bool(unit_effort) & (np.asarray(family.effort) != 0)  # held at Omega_0's centre
        if prior not in ("uniform", "scale-free") or estimator not in ("mean", "median"):
            raise ValueError(f"prior {prior!r} / estimator {estimator!r}: expected uniform|scale-free, mean|median")
        self.estimator = estimator
        self.prior = prior
        self.n_particles = int(n_particles) // 2 * 2
        self.move_sweeps = int(move_sweeps)
        lo, hi = np.asarray(family.omega0_lo, float), np.asarray(family.omega0_hi, float)
        free = prior == "scale-free"
        self._sym = free & np.isclose(lo, -hi) & (hi > 0)  # sign-unknown weights
        self._scaled = self._sym | (free & (lo == 0) & (hi > 0) & (family.effort == 0))  # and the positive ones
        self._zero_z = -self._lo / self._span  # z of theta = 0
        self._floor_z = float(scale_floor) / float(self._span[0])  # one scale for every axis
        self._hi_theta = hi
        self._floor = float(scale_floor)
        self.reset()

    def reset(self) -> None:
        self._truncate(0)
        rng = np.random.default_rng(0)
        if not self._scaled.any():
            half = rng.random((self.n_particles // 2, self.family.dim))
            half = half * self._zhi
            self._z = np.vstack([half, self._zhi - half])  # antithetic: the prior's mean is Omega_0's centre
        else:  # inverse CDF of the scale-free density on [0, hi], a sign-unknown weight's sign +-1 at 1/2
            u = rng.random((self.n_particles, self.family.dim))
            a = self._floor
            sign = np.where(self._sym & (rng.random((self.n_particles, self.family.dim)) < 0.5), -1.0, 1.0)
            theta = np.where(self._scaled, sign * a * ((1.0 + self._hi_theta / a) ** u - 1.0),
                             self._lo + self._span * u * self._zhi)
            self._z = (theta - self._lo) / self._span
        self._z[:, self._fixed] = 0.5 * self._zhi[self._fixed]
        self._states: dict[int, np.ndarray] = {0: self._z}

    def _log_prior(self, z: np.ndarray) -> np.ndarray | float:
        if not self._scaled.any():
            return 0.0
        d = np.abs(z[:, self._scaled] - self._zero_z[self._scaled]) + self._floor_z
        return -np.log(d).sum(axis=1)

    def _centre_z(self) -> np.ndarray:
        if self.explore and self.silent:
            if self.silent == 1:
                return self._z.mean(axis=0)
            draw = np.random.default_rng([self._seed(), self.silent]).integers(len(self._z))
            return self._z[draw].copy()
        if not self.cuts:
            return 0.5 * self._zhi
        if self.estimator == "median":  # coordinate-wise: robust to the lapse floor's far mass
            return np.median(self._z, axis=0)
        return self._z.mean(axis=0)

    def _shape_z(self) -> np.ndarray:
        cov = np.cov(self._z.T) if self.cuts else np.diag(self._zhi ** 2 / 12.0)
        cov[self._fixed, :] = cov[:, self._fixed] = 0.0
        r = self.family.dim
        w, v = np.linalg.eigh(cov * (r + 2))  # a uniform ellipsoid of shape E has covariance E E^T / (r + 2)
        return (v * np.sqrt(np.maximum(w, 0.0))) @ v.T

    @property
    def volume(self) -> float:
        """The uncertainty ellipsoid's volume in the learnt weights (a held unit weight has no width)."""
        free, e = ~self._fixed, self.ellipsoid
        return Ellipsoid(e.centre[free], e.shape[np.ix_(free, free)]).volume

    def _seed(self) -> int:
        """A seed from the whole cut history (bit-exact for the same cuts)."""
        h = hashlib.sha256(np.ascontiguousarray(self._unit_n).tobytes())
        h.update(np.ascontiguousarray(self._unit_c).tobytes())
        h.update(np.ascontiguousarray(self._log_out).tobytes())
        return int.from_bytes(h.digest()[:8], "little")

    def _log_post(self, z: np.ndarray, sl: slice = slice(None)) -> np.ndarray:
        inside = z @ self._unit_n[sl].T <= self._unit_c[sl]
        return np.where(inside, self._log_in[sl], self._log_out[sl]).sum(axis=1)

    def _update(self, n_new: int) -> None:
        m = len(self.cuts)
        rng = np.random.default_rng(self._seed())
        z = self._z
        logw = self._log_post(z, slice(m - n_new, m))
        w = np.exp(logw - logw.max())
        w /= w.sum()
        n = self.n_particles
        positions = (rng.random() + np.arange(n)) / n  # systematic resampling
        idx = np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)
        z = z[idx]
        lp = self._log_post(z) + self._log_prior(z)
        r = self.family.dim
        for sweep in range(self.move_sweeps):
            cov = np.cov(z.T) + 1e-10 * np.eye(r)
            chol = np.linalg.cholesky(cov)
            scale = (2.38 / math.sqrt(r)) * (1.0 if sweep % 2 == 0 else 0.3)
            prop = np.where(self._fixed, z, z + scale * rng.standard_normal((n, r)) @ chol.T)
            ok = np.all((prop >= 0.0) & (prop <= self._zhi), axis=1)
            inside = np.clip(prop, 0.0, self._zhi)
            lp_prop = np.where(ok, self._log_post(inside) + self._log_prior(inside), -np.inf)
            accept = np.log(rng.random(n)) < lp_prop - lp
            z = np.where(accept[:, None], prop, z)
            lp = np.where(accept, lp_prop, lp)
        self._z = z
        self._states[m] = z

    def undo(self) -> Hyperplane | None:
        """Remove the last cut; the cloud is the one before it (re-updated with the rest of its flight)."""
        if not self.cuts:
            return None
        last = self.cuts[-1]
        m = len(self.cuts) - 1
        for k in [k for k in self._states if k > m]:
            del self._states[k]
        base = max(self._states)
        rest = self.cuts[base:m]
        self._truncate(base)
        self._z = self._states[base]
        if rest:
            self._append(rest)
            self._update(len(rest))
        return last


class ConsensusLearner(ParticleLearner):
    """Design c: the cutting plane's maximum-volume ellipsoid, on the cuts the posterior believes.

    The particle posterior of `ParticleLearner` judges every cut: the posterior mass of its
    half-space is the probability that it is right. theta_k is the centre of the maximum-volume
    ellipsoid inscribed in Omega_0 and the cuts of mass >= KEEP_MASS (the hypothesis-space cutting
    of Xie et al.: a theta survives when it meets the constraints most of the evidence supports).
    A wrong cut is applied as the cutting plane applies it until the cuts after it move the
    posterior's mass to its other side; then it drops out and the ellipsoid returns to theta*'s
    side. Without a wrong cut every cut keeps its mass (a cut through theta_k has mass about
    (1 - eps) / (1 - eps + eps) after its own update) and theta_k is the cutting plane's."""

    KEEP_MASS = 0.5

    def reset(self) -> None:
        super().reset()
        h, b = self._refuser.polytope()
        half = 0.5 * (self.family.omega0_hi - self.family.omega0_lo)
        self._ell = Ellipsoid(self.family.omega0_centre.copy(), np.diag(half))
        self._ells: dict[int, Ellipsoid] = {0: self._ell}
        self.kept: np.ndarray = np.zeros(0, dtype=bool)
        self._kept_at: dict[int, np.ndarray] = {0: self.kept}

    def _update(self, n_new: int) -> None:
        super()._update(n_new)
        m = len(self.cuts)
        inside = self._z @ self._unit_n.T <= self._unit_c
        mass = inside.mean(axis=0)
        kept = mass >= self.KEEP_MASS
        h, b = self._refuser.polytope()
        start = self._ell
        while True:
            cuts = [c for c, k in zip(self.cuts, kept) if k]
            hh = np.vstack([h] + [c.normal for c in cuts]) if cuts else h
            bb = np.concatenate([b, [c.offset for c in cuts]]) if cuts else b
            try:
                self._ell = mve(hh, bb, start=start)
                break
            except (MVEError, ValueError):  # the believed cuts contradict: drop the least believed
                if not kept.any():
                    raise
                kept[np.flatnonzero(kept)[np.argmin(mass[kept])]] = False
        self.kept = kept
        self._ells[m] = self._ell
        self._kept_at[m] = kept

    def undo(self) -> Hyperplane | None:
        if not self.cuts:
            return None
        m = len(self.cuts) - 1
        for d in (self._ells, self._kept_at):
            for k in [k for k in d if k > m]:
                del d[k]
        base = max(k for k in self._states if k <= m)
        self._ell = self._ells[base]
        return super().undo()

    def _centre_z(self) -> np.ndarray:
        return (self._ell.centre - self._lo) / self._span

    def _shape_z(self) -> np.ndarray:
        return self._ell.shape / self._span[:, None]


def make_learner(name: str, family: CostFamily):
    """The learner `name` of LEARNERS.

    "robust", the design that won on the operator population, is the particle posterior with the
    scale-free prior, lapse ROBUST_LAPSE, its coordinate-wise median as theta_k, and after a silent
    failed flight the mean, then posterior draws (explore), the effort weight held as the unit. "override" (the
    cutting plane with the same-flight override, companion/core/robust_evidence.py), "consensus"
    (the maximum-volume ellipsoid on the cuts a particle posterior believes), "particles" (uniform
    prior, mean), "soft-centre" and "evidence" are the other designs measured, kept for research."""
    if name == "cutting-plane":
        return Learner(family)
    if name == "robust":
        return ParticleLearner(family, base_lapse=ROBUST_LAPSE, n_particles=ROBUST_PARTICLES,
                               move_sweeps=ROBUST_SWEEPS, estimator="median", prior="scale-free", explore=True,
                               unit_effort=True)
    if name == "consensus":
        return ConsensusLearner(family)
    if name == "particles":
        return ParticleLearner(family)
    if name == "soft-centre":
        from companion.core.robust_soft import SoftCentreLearner

        return SoftCentreLearner(family)
    if name in ("evidence", "override"):
        from companion.core.robust_evidence import EvidenceLearner

        if name == "override":
            return EvidenceLearner(family, push_limit=None)
        return EvidenceLearner(family)
    raise ValueError(f"unknown learner {name!r}; choose from {', '.join(LEARNERS)}")


def with_trust(cut: Hyperplane, trust: float) -> Hyperplane:
    """The same half-space with this trust."""
    return replace(cut, trust=float(trust))
