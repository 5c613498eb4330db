"""What the robust learners (companion/core/robust.py, robust_soft.py) share: each cut's lapse
from its trust, Omega_0's unit coordinates, the cutting plane's refusals, cut bookkeeping and the
bit-exact restore from the journal (cuts by flight, and the count of silent flights).
"""
from __future__ import annotations

import itertools
import math

import numpy as np

from companion.core.cost import CostFamily
from companion.core.hyperplane import Hyperplane
from companion.core.learner import MAX_EFFORT_COSINE, CutOutcome, Learner
from companion.core.mve import Ellipsoid

LAPSE = 0.05  # base probability that a trusted correction's half-space is wrong
MAX_LAPSE = 0.5  # a cut never counts against its own side


def lapse(trust: float, base: float = LAPSE) -> float:
    """eps_i of a cut of this trust (see the module docstring)."""
    t = float(trust) if math.isfinite(trust) else 0.0
    return float(min(MAX_LAPSE, max(base, 1.0 - (1.0 - base) * min(1.0, max(0.0, t)))))


class _RobustBase:
    """Shared: Omega_0's unit coordinates, refusals (as Learner's), cut bookkeeping, restore."""

    def __init__(self, family: CostFamily, max_effort_cosine: float = MAX_EFFORT_COSINE, base_lapse: float = LAPSE):
        self.family = family
        self.max_effort_cosine = max_effort_cosine
        self.base_lapse = base_lapse
        self._refuser = Learner(family, max_effort_cosine)  # only its `_refusal` and `polytope` box are used
        self._lo = np.asarray(family.omega0_lo, dtype=float)
        span = np.asarray(family.omega0_hi, dtype=float) - self._lo
        self._span = np.full(family.dim, float(span.max()))  # one scale for every axis (see the docstring)
        self._zhi = span / self._span  # Omega_0 in z: [0, zhi]
        self.cuts: list[Hyperplane] = []
        self._unit_n = np.zeros((0, family.dim))  # cuts in unit coordinates: n_z . z <= c_z
        self._unit_c = np.zeros(0)
        self._log_in = np.zeros(0)  # log(1 - eps_i)
        self._log_out = np.zeros(0)  # log(eps_i)
        self.silent = 0  # whole flights failed without an applied cut since the cut set last changed

    # ---------------------------------------------------------------- cuts
    def _unit(self, cut: Hyperplane) -> tuple[np.ndarray, float]:
        n = cut.normal * self._span
        c = cut.offset - float(cut.normal @ self._lo)
        s = float(np.linalg.norm(n))
        return n / s, c / s

    def _append(self, cuts: list[Hyperplane]) -> None:
        for cut in cuts:
            n, c = self._unit(cut)
            eps = lapse(getattr(cut, "trust", 1.0), self.base_lapse)
            self.cuts.append(cut)
            self._unit_n = np.vstack([self._unit_n, n])
            self._unit_c = np.append(self._unit_c, c)
            self._log_in = np.append(self._log_in, math.log1p(-eps))
            self._log_out = np.append(self._log_out, math.log(eps))

    def _truncate(self, m: int) -> None:
        self.silent = 0
        del self.cuts[m:]
        self._unit_n, self._unit_c = self._unit_n[:m], self._unit_c[:m]
        self._log_in, self._log_out = self._log_in[:m], self._log_out[:m]

    def polytope(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, b) of Omega_0 and every cut taught (the hard polytope; it may be empty here)."""
        h, b = self._refuser.polytope()
        if not self.cuts:
            return h, b
        return (np.vstack([h, [c.normal for c in self.cuts]]),
                np.concatenate([b, [c.offset for c in self.cuts]]))

    def add_cut(self, cut: Hyperplane) -> CutOutcome:
        return self.add_cuts([cut])[0]

    def add_cuts(self, cuts: list[Hyperplane]) -> list[CutOutcome]:
        """Apply a flight's cuts together (one posterior / centre update); a refused cut (malformed,
        or bounding only the effort weight, as `Learner` refuses it) is left out."""
        refusals = [self._refuser._refusal(c) for c in cuts]
        valid = [c for c, why in zip(cuts, refusals) if why is None]
        if valid:
            self._append(valid)
            self._update(len(valid))
            self.silent = 0
        return [CutOutcome(c, why is None, why or "applied") for c, why in zip(cuts, refusals)]

    def silent_flight(self) -> None:
        """A whole failed flight gave no applied cut (nothing seen to correct, or every press
        filtered out): counted, see `ParticleLearner`'s explore."""
        self.silent += 1

    def restore(self, cuts: list[Hyperplane], flights: list[int] | None = None, silent: int = 0) -> list[CutOutcome]:
        """Rebuild from a journal of applied cuts, a flight's cuts together (as `add_cuts` applied
        them), and the count of silent flights since the cut set last changed (`silent_flight`):
        the same theta_k to the bit. Without `flights`, one by one."""
        if isinstance(silent, bool) or not isinstance(silent, (int, np.integer)) or silent < 0:
            raise ValueError(f"restore: silent must be a count of flights, not {silent!r}")
        if flights is not None and len(flights) != len(cuts):
            raise ValueError(f"restore: {len(cuts)} cuts but {len(flights)} flight numbers")
        self.reset()
        outcomes: list[CutOutcome] = []
        for _, group in itertools.groupby(zip(cuts, flights or range(len(cuts))), key=lambda cf: cf[1]):
            outcomes += self.add_cuts([c for c, _ in group])
        self.silent = int(silent)
        return outcomes

    def _to_theta(self, z: np.ndarray) -> np.ndarray:
        return self._lo + self._span * z

    @property
    def theta(self) -> np.ndarray:
        return self._to_theta(self._centre_z()).copy()

    @property
    def ellipsoid(self) -> Ellipsoid:
        """The uncertainty as an ellipsoid around theta_k (theta coordinates)."""
        shape_z = self._shape_z()
        shape = self._span[:, None] * shape_z
        shape = 0.5 * (shape @ shape.T)
        w, v = np.linalg.eigh(shape + shape.T)
        return Ellipsoid(self.theta, (v * np.sqrt(np.maximum(w, 0.0))) @ v.T)

    @property
    def volume(self) -> float:
        return self.ellipsoid.volume
