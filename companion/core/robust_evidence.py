"""The cutting plane with an evidence-driven repair: a wrong cut is set aside when the corrections
after it keep pushing against its face, and put back when they push the other way.

theta_k is the centre of the maximum-volume ellipsoid inscribed in Omega_0 and every cut taught so
far except the set-aside ones D (|D| <= MAX_SET_ASIDE): the cutting plane's query point, which
bisects the one weight that matters fast (companion/core/learner.py). While D is empty the learner
is the cutting plane, solve for solve (the same `mve` calls with the same warm starts).

Evidence. Every cut passes through theta_k and says theta* lies towards -n_j (its half-space
{n_j . theta <= n_j . theta_k}). For an earlier cut i whose face bounds the current ellipsoid
(its margin at theta_k at most NEAR_WIDTHS times the ellipsoid's half-width along n_i, which
holds for any set-aside cut that theta_k violates), a flight's cut j *pushes against* i when
-n_j . n_i > PUSH_COSINE (it says theta* is beyond i's face); it *backs* i when n_j . n_i >
PUSH_COSINE (it says theta* is on i's side) and theta_k lies within NEAR_WIDTHS half-widths of
the face on either side (beyond that, theta_k has overshot a theta* that lies beyond the face,
and a cut back towards the face says nothing about the face itself). A cut's score is pushes - BACK_WEIGHT * backs,
each flight counting at most once per cut; the MAX_SET_ASIDE cuts of highest score >= PUSH_LIMIT
are set aside. A hypothesis "these cuts are wrong" thus costs PUSH_LIMIT flights of evidence per
cut (the prior eps^|D| of a lapse model, in flights), and is ranked by the corrections that
agree with it, not by the volume it frees: the flat-lapse posterior, which rewards volume, pulls
theta away from the thin success set (measured: README.md, "Robust learner"). When the cut was
right, the set-aside moves theta_k beyond its face, the next corrections push back across it and
restore it; the cost is a flight or two. This is the probabilistic-bisection view of a noisy
oracle (Waeber, Frazier and Henderson 2013): an answer is outweighed by later answers, not
deleted; and, as in corruption-robust contextual search (Paes Leme, Podimata and Schneider,
arXiv 2206.07528), a corrupted answer costs O(1) rounds once the later answers contradict it.

Within a flight, two cuts with opposite normals (n_a . n_b < -OPPOSE_COSINE) say theta* lies on
both sides of theta_k: the one from the earlier press is rejected (the person corrected
themselves, a slip re-pressed), else the ellipsoid collapses to a slab through theta_k.

With `use_outcomes`, a push counts only on a flight that did not improve on the best flight so
far (more gates passed, or a landing error below PROGRESS_RATIO of the best): pushes that move
the task forward are the legitimate pattern of a true theta* just inside a face. The outcome of
each flight must be passed to `add_cuts` and to `restore` (from the journal's flights): neither
TeachingSession nor the daemon does so, so this option is for offline research only.

theta_k is a deterministic function of the applied cuts, their flights (and outcomes), so
`restore` gets it to the bit.
"""
from __future__ import annotations

import itertools

import numpy as np

from companion.core.cost import CostFamily
from companion.core.hyperplane import Hyperplane
from companion.core.learner import MAX_EFFORT_COSINE, CutOutcome, Learner
from companion.core.mve import Ellipsoid, MVEError, mve

PUSH_COSINE = 0.3
NEAR_WIDTHS = 1.5
PUSH_LIMIT = 4
BACK_WEIGHT = 2.0
MAX_SET_ASIDE = 9
OPPOSE_COSINE = 0.9
PROGRESS_RATIO = 0.8


class EvidenceLearner:
    """Cutting plane on all cuts but the set-aside ones; see the module docstring."""

    def __init__(self, family: CostFamily, max_effort_cosine: float = MAX_EFFORT_COSINE, *,
                 push_limit: int | None = PUSH_LIMIT, push_cosine: float = PUSH_COSINE, back_weight: float = BACK_WEIGHT,
                 max_set_aside: int = MAX_SET_ASIDE, use_outcomes: bool = False, override: bool = True):
        self.family = family
        self.max_effort_cosine = max_effort_cosine
        self.push_limit = push_limit
        self.push_cosine = push_cosine
        self.back_weight = back_weight
        self.max_set_aside = max_set_aside
        self.use_outcomes = use_outcomes
        self.override = override
        self._cp = Learner(family, max_effort_cosine)  # the cutting plane on the believed cuts
        self.reset()

    # ------------------------------------------------------------ interface
    def reset(self) -> None:
        self._cp.reset()
        self.cuts: list[Hyperplane] = []  # every applied cut, set aside or not
        self._flights: list[int] = []  # the flight group of each cut
        self._outcomes: list = []  # per flight group: its outcome (or None)
        self._pushes = np.zeros(0)
        self._backs = np.zeros(0)
        self.set_aside: tuple[int, ...] = ()
        self._best = None  # (gates passed, landing error) of the best flight so far

    @property
    def theta(self) -> np.ndarray:
        return self._cp.theta

    @property
    def ellipsoid(self) -> Ellipsoid:
        return self._cp.ellipsoid

    @property
    def volume(self) -> float:
        return self._cp.volume

    def polytope(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, b) of Omega_0 and the cuts believed now."""
        return self._cp.polytope()

    def add_cut(self, cut: Hyperplane) -> CutOutcome:
        return self.add_cuts([cut])[0]

    def add_cuts(self, cuts: list[Hyperplane], outcome=None) -> list[CutOutcome]:
        """One flight's cuts; `outcome` (gates passed, landing error in m) of the flight they came
        from, used with `use_outcomes`."""
        group = len(self._outcomes)
        self._outcomes.append(outcome)
        progress = self._progress(outcome)
        refusals = [self._cp._refusal(c) for c in cuts]
        if self.override:
            self._override(cuts, refusals)
        valid = [c for c, why in zip(cuts, refusals) if why is None]
        before = self._cp.ellipsoid
        n_before = len(self._cp.cuts)
        applied_outcomes = self._cp.add_cuts(valid) if valid else []
        applied = self._cp.cuts[n_before:]
        it = iter(applied_outcomes)
        outcomes = [next(it) if why is None else CutOutcome(c, False, why) for c, why in zip(cuts, refusals)]
        if applied:
            self._evidence(before, applied, count_pushes=not progress)
            self.cuts.extend(applied)
            self._flights.extend([group] * len(applied))
            self._pushes = np.append(self._pushes, np.zeros(len(applied)))
            self._backs = np.append(self._backs, np.zeros(len(applied)))
            self._rehypothesise()
        return outcomes

    def undo(self) -> Hyperplane | None:
        """Remove the last applied cut: the learner replays the rest (same flights, same outcomes)."""
        if not self.cuts:
            return None
        last = self.cuts[-1]
        cuts, flights, outcomes = self.cuts[:-1], self._flights[:-1], self._outcomes
        self._replay(cuts, flights, outcomes)
        return last

    def silent_flight(self) -> None:
        """A whole flight failed without an applied cut: nothing to learn (as the cutting plane)."""

    def restore(self, cuts: list[Hyperplane], flights: list[int] | None = None,
                outcomes: dict | None = None, silent: int = 0) -> list[CutOutcome]:
        """Rebuild from a journal of applied cuts, a flight's cuts together; `outcomes` maps a
        flight number to its (gates passed, landing error) where `use_outcomes` needs it. `silent`
        flights do not move it."""
        if flights is None:
            flights = list(range(len(cuts)))
        if len(flights) != len(cuts):
            raise ValueError(f"restore: {len(cuts)} cuts but {len(flights)} flight numbers")
        groups = [k for k, _ in itertools.groupby(flights)]
        per_group = [None if outcomes is None else outcomes.get(k) for k in groups]
        index = {k: i for i, k in enumerate(groups)}
        return self._replay(cuts, [index[k] for k in flights], per_group)

    # ------------------------------------------------------------ internals
    def _replay(self, cuts, groups, group_outcomes) -> list[CutOutcome]:
        self.reset()
        out: list[CutOutcome] = []
        by_group = {g: [c for c, gg in zip(cuts, groups) if gg == g] for g in dict.fromkeys(groups)}
        for g in range(len(group_outcomes) if group_outcomes else 0):
            if g in by_group:
                out += self.add_cuts(by_group[g], group_outcomes[g])
            else:
                self.add_cuts([], group_outcomes[g])
        for g in by_group:
            if not group_outcomes or g >= len(group_outcomes):
                out += self.add_cuts(by_group[g])
        return out

    def _progress(self, outcome) -> bool:
        """Did this flight improve on the best so far (only with `use_outcomes`)?"""
        if not self.use_outcomes or outcome is None:
            return False
        gates, land = int(outcome[0]), float(outcome[1])
        best = self._best
        if best is None:
            self._best = (gates, land)
            return False
        better = gates > best[0] or (gates == best[0] and land < PROGRESS_RATIO * best[1])
        if gates > best[0] or (gates == best[0] and land < best[1]):
            self._best = (gates, land)
        return better

    def _override(self, cuts, refusals) -> None:
        """Of two opposite cuts of one flight, reject the one from the earlier press."""
        idx = [i for i, why in enumerate(refusals) if why is None]
        for a, b in itertools.combinations(idx, 2):
            if refusals[a] is not None or refusals[b] is not None:
                continue
            if float(cuts[a].normal @ cuts[b].normal) < -OPPOSE_COSINE:
                ta, tb = max(cuts[a].steps, default=0), max(cuts[b].steps, default=0)
                early = a if ta <= tb else b
                refusals[early] = "overridden by a later opposite correction in the same flight"

    def _evidence(self, ell: Ellipsoid, new: list[Hyperplane], count_pushes: bool) -> None:
        """Pushes and backs of the earlier cuts from this flight's cuts made at ell's centre."""
        if not self.cuts:
            return
        n_old = np.array([c.normal for c in self.cuts])
        b_old = np.array([c.offset for c in self.cuts])
        margin = b_old - n_old @ ell.centre
        half_width = np.linalg.norm(ell.shape.T @ n_old.T, axis=0)
        near = margin <= NEAR_WIDTHS * half_width  # the face bounds the ellipsoid, or theta_k violates it
        close = np.abs(margin) <= NEAR_WIDTHS * half_width  # ... and theta_k is not far beyond it
        cos = n_old @ np.array([c.normal for c in new]).T  # (old, new)
        push = near & np.any(cos < -self.push_cosine, axis=1)
        back = close & np.any(cos > self.push_cosine, axis=1)
        both = push & back
        if count_pushes:
            self._pushes += push & ~both
        self._backs += back & ~both

    def _rehypothesise(self) -> None:
        """Set aside the cuts of highest score >= push_limit (at most max_set_aside)."""
        if self.push_limit is None:  # set-aside off: the cutting plane with the same-flight override
            return
        score = self._pushes - self.back_weight * self._backs
        order = sorted((i for i in range(len(score)) if score[i] >= self.push_limit),
                       key=lambda i: (-score[i], i))
        new = tuple(sorted(order[:self.max_set_aside]))
        if new == self.set_aside:
            return
        believed = [c for i, c in enumerate(self.cuts) if i not in new]
        h, b = self._cp._box_h, self._cp._box_b
        if believed:
            h = np.vstack([h] + [c.normal for c in believed])
            b = np.concatenate([b, [c.offset for c in believed]])
        try:
            ell = mve(h, b)
        except (MVEError, ValueError):  # the believed cuts do not leave an interior: keep the hypothesis
            return
        self.set_aside = new
        self._cp.cuts = believed
        self._cp._ellipsoids = [self._cp._box_ellipsoid()] + [None] * (len(believed) - 1) + [ell] if believed \
            else [self._cp._box_ellipsoid()]
