"""Cutting-plane learner over the weight space (paper III, ref. [8]).

The hypothesis set is Omega_k = Omega_0 (a box, eq. 13-15) intersected with every cut
taught so far; the next weights theta_{k+1} are the centre of its maximum-volume
inscribed ellipsoid, and that ellipsoid's volume is the learner's uncertainty. A cut
that would leave Omega_k empty contradicts what was taught before: it is rejected with
a reason, never applied. So is a cut that bounds only the effort weight (its normal within
arccos(max_effort_cosine) of the |u|^2 feature's axis): a climb or descend press in the last
few tenths of a second of a flight, where u_t hardly moves the positions any more, so its
eq. 6 half-space says how costly thrust is and nothing about where to fly (measured: with
such cuts applied, an early one often pins the effort weight and blocks the task; see
docs/decisions.md). `undo` removes the last applied cut; `reset` returns to Omega_0.

A flight's cuts are applied together (`add_cuts`): one ellipsoid solve for Omega_k and all of
them, not one per cut (a flight's 2-3 cuts cost one solve; measured in docs/decisions.md). The session's
cuts pass through theta_k, the centre of the current ellipsoid, so together they leave an interior
unless their normals are positively dependent (0 in their convex hull: two opposite normals, or
three at 120 degrees); only where that solve fails are they applied one by one, which finds the
cut that would empty Omega_k. The ellipsoids between a flight's cuts are solved only if
an `undo` needs one.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from companion.core.cost import CostFamily
from companion.core.hyperplane import Hyperplane
from companion.core.mve import Ellipsoid, MVEError, chebyshev_centre, mve

MIN_INTERIOR_RADIUS = 1e-9  # a polytope whose largest ball is smaller than this counts as empty
MAX_EFFORT_COSINE = 0.9  # a cut whose unit normal has |n . e_effort| >= this bounds only the effort weight


@dataclass(frozen=True)
class CutOutcome:
    """What the learner did with one cut."""

    hyperplane: Hyperplane | None  # None when the correction gave no cut at all
    accepted: bool
    reason: str  # "applied", or why it was rejected


class Learner:
    """Omega_k as cuts on top of Omega_0; theta_k as the MVE centre."""

    def __init__(self, family: CostFamily, max_effort_cosine: float = MAX_EFFORT_COSINE):
        self.family = family
        self.max_effort_cosine = max_effort_cosine  # > 1: every cut is applied
        self._effort_axis = family.effort / np.linalg.norm(family.effort)
        r = family.dim
        self._box_h = np.vstack([np.eye(r), -np.eye(r)])
        self._box_b = np.concatenate([family.omega0_hi, -family.omega0_lo])
        self.cuts: list[Hyperplane] = []
        # the ellipsoid after each cut (entry 0: Omega_0's); None inside a flight's cuts until an undo needs it
        self._ellipsoids: list[Ellipsoid | None] = [self._box_ellipsoid()]

    def _box_ellipsoid(self) -> Ellipsoid:
        half = 0.5 * (self.family.omega0_hi - self.family.omega0_lo)
        return Ellipsoid(self.family.omega0_centre.copy(), np.diag(half))

    @property
    def theta(self) -> np.ndarray:
        """theta_k: the centre of the current ellipsoid."""
        return self.ellipsoid.centre.copy()

    @property
    def ellipsoid(self) -> Ellipsoid:
        """The maximum-volume ellipsoid inscribed in Omega_k."""
        if self._ellipsoids[-1] is None:  # an undo inside a flight's cuts: solve it now
            h, b = self.polytope()
            start = next(e for e in reversed(self._ellipsoids) if e is not None)
            self._ellipsoids[-1] = mve(h, b, start=start)
        return self._ellipsoids[-1]

    @property
    def volume(self) -> float:
        """Volume of the current ellipsoid (the learner's uncertainty)."""
        return self.ellipsoid.volume

    def polytope(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, b) with Omega_k = {theta : H theta <= b}."""
        if not self.cuts:
            return self._box_h, self._box_b
        h = np.vstack([self._box_h, [c.normal for c in self.cuts]])
        b = np.concatenate([self._box_b, [c.offset for c in self.cuts]])
        return h, b

    def _refusal(self, cut: Hyperplane) -> str | None:
        """Why the cut is not applied whatever Omega_k is (malformed, or it bounds only the effort
        weight), or None."""
        if cut.normal.shape != (self.family.dim,) or not (
                np.all(np.isfinite(cut.normal)) and np.isfinite(cut.offset)):
            return "malformed cut (wrong dimension or not finite)"
        if abs(float(cut.normal @ self._effort_axis)) >= self.max_effort_cosine * np.linalg.norm(cut.normal):
            return "late: bounds only the effort weight"
        return None

    def add_cut(self, cut: Hyperplane) -> CutOutcome:
        """Intersect Omega_k with the cut, unless that would empty it."""
        refusal = self._refusal(cut)
        if refusal is not None:
            return CutOutcome(cut, False, refusal)
        h, b = self.polytope()
        h, b = np.vstack([h, cut.normal]), np.append(b, cut.offset)
        try:
            ellipsoid = mve(h, b, start=self.ellipsoid)
        except ValueError as err:  # scipy's LP refuses data it cannot scale (a cut of 1e308 from a damaged journal)
            return CutOutcome(cut, False, f"ellipsoid solver failed: {err}")
        except MVEError as err:
            try:
                _, radius = chebyshev_centre(h, b)
            except MVEError:
                radius = math.inf  # not known to be empty: report the solver's own failure
            if radius <= MIN_INTERIOR_RADIUS:
                return CutOutcome(cut, False, "inconsistent with earlier corrections: it would empty the hypothesis set")
            return CutOutcome(cut, False, f"ellipsoid solver failed: {err}")
        self.cuts.append(cut)
        self._ellipsoids.append(ellipsoid)
        return CutOutcome(cut, True, "applied")

    def add_cuts(self, cuts: list[Hyperplane]) -> list[CutOutcome]:
        """Apply a flight's cuts: one ellipsoid solve for Omega_k and all the cuts that are not
        refused; one by one (each checked against those applied before it) if that fails."""
        refusals = [self._refusal(c) for c in cuts]
        valid = [c for c, why in zip(cuts, refusals) if why is None]
        if len(valid) < 2:
            return [self.add_cut(c) for c in cuts]
        h, b = self.polytope()
        h = np.vstack([h] + [c.normal for c in valid])
        b = np.concatenate([b, [c.offset for c in valid]])
        try:
            ellipsoid = mve(h, b, start=self.ellipsoid)
        except (ValueError, MVEError):  # some cut empties Omega_k (or the solve failed): find which
            return [self.add_cut(c) for c in cuts]
        self.cuts.extend(valid)
        self._ellipsoids.extend([None] * (len(valid) - 1) + [ellipsoid])
        return [CutOutcome(c, why is None, why or "applied") for c, why in zip(cuts, refusals)]

    def undo(self) -> Hyperplane | None:
        """Remove the last applied cut; returns it (None if there was none)."""
        if not self.cuts:
            return None
        self._ellipsoids.pop()
        return self.cuts.pop()

    def reset(self) -> None:
        """Back to Omega_0."""
        self.cuts.clear()
        del self._ellipsoids[1:]

    def silent_flight(self) -> None:
        """A whole flight failed without an applied cut. The paper's learner takes nothing from it:
        theta_k only moves with a cut."""

    def restore(self, cuts: list[Hyperplane], flights: list[int] | None = None, silent: int = 0) -> list[CutOutcome]:
        """Rebuild Omega_k from a journal of applied cuts (resume after a restart): the cuts of
        one flight (consecutive equal entries of `flights`) together, as `add_cuts` applied them,
        so theta_k is the one solved before the restart, to the bit (unless a flight's cuts had to
        be applied one by one, where one was rejected); without `flights`, one by one. `silent`
        (flights without a cut since the last one) does not move the cutting plane."""
        self.reset()
        if flights is None:
            return [self.add_cut(c) for c in cuts]
        if len(flights) != len(cuts):
            raise ValueError(f"restore: {len(cuts)} cuts but {len(flights)} flight numbers")
        outcomes: list[CutOutcome] = []
        for _, flight_cuts in itertools.groupby(zip(cuts, flights), key=lambda cut_flight: cut_flight[1]):
            outcomes += self.add_cuts([cut for cut, _ in flight_cuts])
        return outcomes
