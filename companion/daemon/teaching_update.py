"""The update after a flight (paper Fig. 1, the robot's side between flights): the filter's verdict
on the flight's journaled presses, the accepted ones as cuts, theta_{k+1} the ellipsoid's centre,
the new plan; also undo / reset (Omega_k rebuilt from the journal) and resume after a restart.

Planner failures keep the last good plan, journaled and told to the station (DESIGN.md, "Bad
input and faults"). Runs on the main thread.
"""
from __future__ import annotations

import collections
import logging
import math

import numpy as np

from companion.daemon import protocol as pr
from companion.daemon.announce import SEV_INFO, SEV_NOTICE, SEV_WARNING, Announcer
from companion.daemon.store import Store

log = logging.getLogger("lfc.companion")


def _planner_failures() -> tuple[type[BaseException], ...]:
    """What a failed re-plan raises (the planner and ellipsoid stack is imported late)."""
    from companion.core.mve import MVEError
    from companion.core.planner import PlannerError

    return PlannerError, MVEError, ValueError, ArithmeticError, np.linalg.LinAlgError


class Update:
    """Decide a flight's presses, apply the cuts and re-plan; the journal is written as it goes."""

    def __init__(self, session, correction_filter, store: Store, announcer: Announcer,
                 stats: collections.Counter) -> None:
        self.session = session
        self.filter = correction_filter
        self.store = store
        self.announcer = announcer
        self.stats = stats  # what was taken (planner_failures counted here)

    def decide(self, k: int, whole_flight: bool = True) -> None:
        """The filter's verdict on flight k's presses, their cuts, theta_{k+1}, the new plan (journaled).
        `whole_flight`: flight k flew its plan to the end (not cut short); only then is a flight
        without an applied cut a silent one for the learner (`TeachingSession.update`)."""
        from companion.core.learner import CutOutcome
        from companion.core.teaching import Correction

        out = self.announcer
        out.set_state(pr.State.UPDATING)
        presses = self.store.presses(flight=k)
        self.filter.flush()
        verdicts = []
        for p in presses:
            verdicts.extend(self.filter.push(p.key, p.t_s))
        verdicts.extend(self.filter.flush())
        by_time = collections.defaultdict(list)
        for p in presses:
            by_time[(p.key, p.t_s)].append(p.seq)
        rows, corrections = [], []
        scale = self.store.time_scale(k)  # a press at flown time t belongs to plan time t / s
        for v in verdicts:
            seqs = by_time[(int(v.key), v.t_s)]
            seq = seqs.pop(0) if seqs else -1
            rows.append((seq, "accepted" if v.accepted else "rejected", float(v.probability),
                         None if v.next_key is None else int(v.next_key), v.interval_s))
            out.say(SEV_INFO, f"#{seq} {v.key.name} t={v.t_s:.2f} p={v.probability:.2f} "
                              f"{'accepted' if v.accepted else 'rejected'}")
            out.nvf("verdict", seq if v.accepted else -seq)
            if v.error is not None:
                out.say(SEV_WARNING, f"filter failed on #{seq}: rejected"[:50])
                self.store.event("filter_failure", f"press #{seq}: {v.error}")
            if v.accepted:  # the filter's probability is the correction's trust (the robust learners weigh by it)
                trust = float(v.probability) if 0.0 <= v.probability <= 1.0 else 1.0
                corrections.append(Correction(v.key, v.t_s, self.session.step_of(v.t_s / scale), trust))
        plan_before = self.session.plan
        theta_at = plan_before.theta
        n_cuts = len(self.session.learner.cuts)
        try:
            outcomes, timing = self.session.update(corrections, whole_flight)
            log.info("update: %d corrections, %.0f ms", len(corrections), timing.iteration_ms)
        except _planner_failures() as err:
            # the cuts made before the failure stand (journaled below); the flown plan is kept
            outcomes = [CutOutcome(h, True, "applied") for h in self.session.learner.cuts[n_cuts:]]
            self.session.plan = plan_before
            self.planner_failed(f"{type(err).__name__}: {err}")
        cut_rows = [(o.hyperplane, o.accepted, o.reason) for o in outcomes if o.hyperplane is not None]
        for o in outcomes:
            if not o.accepted:
                out.say(SEV_WARNING, f"cut rejected: {o.reason}"[:50])
        self.session.plan = self._good_plan(self.session.plan, plan_before)
        silent = whole_flight and not any(o.accepted for o in outcomes)
        self.store.decide_flight(k, rows, cut_rows, theta_at, silent=silent)
        out.publish_theta()

    def planner_failed(self, text: str) -> None:
        """Tell the station (STATUSTEXT) and the journal that the last good plan is kept."""
        self.stats["planner_failures"] += 1
        self.announcer.say(SEV_WARNING, f"planner failed, keeping plan: {text}"[:50])
        self.store.event("planner_failure", text)

    def _good_plan(self, plan, keep):
        """`plan` if it can be flown (finite, solved or at least a finite iterate), else `keep`."""
        if not (np.all(np.isfinite(plan.x)) and np.all(np.isfinite(plan.u))):
            self.planner_failed("non-finite plan")
            return keep
        if plan.status.startswith("kept_last_good"):
            self.planner_failed(plan.status)
            return keep
        if not plan.ok:
            self.announcer.say(SEV_WARNING, f"plan: {plan.status}"[:50])
        return plan

    def replan_or_keep(self) -> None:
        """Re-plan for theta_k (undo, reset, resume); on a planner failure keep the plan and say so."""
        before = self.session.plan
        try:
            plan = self.session.planner.solve(self.session.theta)
        except _planner_failures() as err:
            self.planner_failed(f"{type(err).__name__}: {err}")
            return
        self.session.plan = self._good_plan(plan, before)

    def relearn(self) -> None:
        """Undo / reset: rebuild Omega_k from the journal's active cuts and re-plan."""
        self.session.learner.restore(*self.store.active_cuts_with_flights(), silent=self.store.silent_flights())
        self.replan_or_keep()
        self.announcer.publish_theta()

    def _journaled_plan(self, row):
        """Flight `row`'s plan rebuilt from its journaled controls (made the planner's warm start),
        or None where the row has none or they do not fit the planner."""
        from companion.core.planner import PlannerError

        if row.plan_u is None:
            return None
        try:
            return self.session.planner.journaled_plan(row.theta, row.plan_u)
        except (PlannerError, ValueError) as err:
            log.warning("resume: flight %d's journaled plan is not usable (%s)", row.k, err)
            return None

    def _reject_presses(self, k: int, reason: str) -> None:
        """Decide flight k without cuts: its presses cannot be cut against a plan that is not
        known (journaled rejected, the station told), so nothing is lost silently."""
        rows = [(p.seq, "rejected", math.nan, None, None) for p in self.store.presses(flight=k)]
        self.store.decide_flight(k, rows, [], self.session.theta)
        self.store.event("presses_rejected", f"flight {k}: {len(rows)} presses, {reason}")
        self.announcer.say(SEV_WARNING, f"flight {k}: {len(rows)} presses not used, {reason}"[:50])

    def journaled_end(self) -> tuple[bool, str] | None:
        """(success, why) if the journal's session had already ended: a flight passed the gate
        check, or the operator's finish came after its last start. A companion restarted after
        that (e.g. killed on the way back) only returns and lands; it flies no more flights."""
        passed = [f.k for f in self.store.flights() if f.success]
        if passed:
            return True, f"flight {passed[-1]} succeeded"
        controls = [text for _, _, text in self.store.events("control")]
        last = {name: i for i, name in enumerate(controls)}
        if last.get("finish", -1) > last.get("start", -1):
            return False, "the operator finished it"
        return None

    def resume(self) -> int:
        """Rebuild the session from the journal; returns the next flight number."""
        flights = self.store.flights()
        cuts, cut_flights = self.store.active_cuts_with_flights()
        silent = self.store.silent_flights()
        if cuts or silent:
            outcomes = self.session.learner.restore(cuts, cut_flights, silent=silent)
            bad = [o for o in outcomes if not o.accepted]
            if bad:
                log.warning("resume: %d journaled cuts no longer apply", len(bad))
        if not flights:
            if cuts:
                self.replan_or_keep()
            return 1
        last = flights[-1]
        th = ", ".join(f"{v:.4f}" for v in self.session.theta)
        self.store.event("resume", f"theta=[{th}] cuts={len(self.session.learner.cuts)} last_flight={last.k} "
                                   f"outcome={last.outcome}")
        self.announcer.say(SEV_NOTICE, f"resumed: {len(self.session.learner.cuts)} cuts, flight {last.k}")
        self.announcer.flight_k = last.k
        flown = self._journaled_plan(last)  # also the next solve's warm start, as without the restart
        whole = last.outcome == "flown"
        if not last.decided and last.outcome is None:
            self.store.end_flight(last.k, "interrupted", None, None, None, False)
        if not last.decided and flown is not None:
            # the interrupted flight: decide its journaled presses on the plan it flew
            self.session.plan = flown
            self.decide(last.k, whole_flight=whole)
        else:
            if not last.decided:
                self._reject_presses(last.k, "plan not journaled")
            self.replan_or_keep()
        return last.k + 1
