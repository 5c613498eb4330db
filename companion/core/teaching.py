"""One teaching session: plan with theta_k, turn the flight's accepted presses into cuts,
update theta, re-plan (the loop of paper Fig. 1). Pure of I/O: the daemon's teaching loop
(companion.daemon.teaching_loop) drives it over MAVLink, `lfc learn` drives it offline with a
simulated operator (lfc.research.offline).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from companion.core.cost import cost_family
from companion.core.hyperplane import Hyperplane, UninformativeCorrection, correction_cut
from companion.core.keys import Key
from companion.core.learner import CutOutcome
from companion.core.planner import PlanResult, Planner
from companion.core.robust import DEFAULT_LEARNER, make_learner, with_trust
from companion.core.scenario import GateCheck, Scenario


@dataclass(frozen=True)
class Correction:
    """An accepted press, placed on the plan: key, press time since flight start, plan step."""

    key: Key
    t_s: float
    step: int
    trust: float = 1.0  # the filter's probability that the press was meant (Verdict.probability)


@dataclass(frozen=True)
class UpdateTiming:
    """Milliseconds of one learning iteration: cuts (adjoint), ellipsoid, re-plan."""

    cut_ms: float
    mve_ms: float
    plan_ms: float

    @property
    def iteration_ms(self) -> float:
        return self.cut_ms + self.mve_ms + self.plan_ms


class TeachingSession:
    """Planner + learner for one scenario and cost family."""

    def __init__(self, scenario: Scenario, cost: str = "4d", *, combine_cuts: bool = False,
                 cut_through_theta: bool = True, learner: str = DEFAULT_LEARNER):
        self.scenario = scenario
        self.family = cost_family(cost)
        self.planner = Planner(scenario, self.family)
        self.learner = make_learner(learner, self.family)  # "cutting-plane": Learner
        self.combine_cuts = combine_cuts
        self.cut_through_theta = cut_through_theta
        self.plan: PlanResult = self.planner.solve(self.learner.theta)
        # The first plan (theta_0, Omega_0's centre) flies from start to target: the
        # planner's further first guess whenever a warm start does not converge.
        self.planner.fallback_u = self.plan.u.copy() if self.plan.ok else None

    @property
    def theta(self) -> np.ndarray:
        return self.learner.theta

    def check(self, plan: PlanResult | None = None) -> GateCheck:
        """Task success of a plan (default: the current one)."""
        return self.scenario.check((plan or self.plan).pos_enu_m)

    def step_of(self, t_s: float) -> int:
        """Plan step at which a press made t_s after the flight started arrived (a press before the
        start or after the end is the first or last step). ValueError for a time that is not finite."""
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"a press time must be a finite number of seconds, not {t_s}")
        return int(np.clip(round(t_s / self.scenario.dt_s), 0, self.scenario.horizon_steps))

    def cuts_for(self, plan: PlanResult, corrections: list[Correction]) -> tuple[list[Hyperplane], list[CutOutcome]]:
        """Cuts of the flight's accepted corrections (one each, or one summed cut), and the
        outcomes of corrections that gave no cut (their half-space does not involve theta)."""
        if not corrections:
            return [], []
        g_mat, g_vec = self.planner.control_gradient(plan)
        groups = [corrections] if self.combine_cuts else [[c] for c in corrections]
        cuts, skipped = [], []
        for group in groups:
            try:
                cut = correction_cut(g_mat, g_vec, [(c.step, c.key.direction) for c in group],
                                     through=plan.theta if self.cut_through_theta else None)
                # a cut's trust: its corrections' mean filter probability (the cutting plane ignores it)
                cuts.append(with_trust(cut, sum(c.trust for c in group) / len(group)))
            except UninformativeCorrection as err:
                skipped.append(CutOutcome(None, False, str(err)))
        return cuts, skipped

    def update(self, corrections: list[Correction], whole_flight: bool = True) -> tuple[list[CutOutcome], UpdateTiming]:
        """Cut with the corrections of the flight just flown (a failed one: a success ends the
        session), move theta, re-plan. A whole flight without an applied cut is told to the learner
        (`silent_flight`); a flight cut short is not, its silence says nothing of the plan's end."""
        t0 = time.perf_counter()
        n_cuts = len(self.learner.cuts)
        try:
            cuts, skipped = self.cuts_for(self.plan, corrections)
            t1 = time.perf_counter()
            outcomes = skipped + self.learner.add_cuts(cuts)
        finally:  # also where the cuts fail: the learner hears of the silence the journal records
            if whole_flight and len(self.learner.cuts) == n_cuts:
                self.learner.silent_flight()
        t2 = time.perf_counter()
        self.plan = self.planner.solve(self.learner.theta)
        t3 = time.perf_counter()
        return outcomes, UpdateTiming(1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2))
