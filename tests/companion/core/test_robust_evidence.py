"""The evidence learner (companion/core/robust_evidence.py): the cutting plane solve for solve
while nothing is set aside, bit-exact restore and undo, a planted wrong cut set aside by the
corrections after it, and a slip overridden by its re-press in the same flight."""
import numpy as np

from companion.core.cost import cost_family
from companion.core.hyperplane import Hyperplane
from companion.core.learner import Learner
from companion.core.robust_evidence import EvidenceLearner


def _central_cut(theta_k, theta_star, rng, flip=False, step=0):
    d = theta_star - theta_k
    n = -d / np.linalg.norm(d) + 0.3 * rng.standard_normal(len(d))
    n[-1] = 0.0
    n /= np.linalg.norm(n)
    if flip:
        n = -n
    return Hyperplane(n, float(n @ theta_k), (step,))


STAR = np.array([1.0, -2.0, 0.5, 0.25])


def test_is_the_cutting_plane_while_nothing_is_set_aside():
    fam = cost_family("4d")
    cp, ev = Learner(fam), EvidenceLearner(fam, push_limit=10 ** 6, override=False)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(8):
        cp.add_cuts([_central_cut(cp.theta, STAR, rng_a), _central_cut(cp.theta, STAR, rng_a)])
        ev.add_cuts([_central_cut(ev.theta, STAR, rng_b), _central_cut(ev.theta, STAR, rng_b)])
        assert cp.theta.tobytes() == ev.theta.tobytes()


def test_restore_and_undo_are_bit_exact_with_a_set_aside_cut():
    fam = cost_family("4d")
    a = EvidenceLearner(fam, push_limit=3)
    rng = np.random.default_rng(2)
    flights = []
    for k in range(20):
        outcomes = a.add_cuts([_central_cut(a.theta, STAR, rng, flip=k == 0, step=k)])
        assert all(o.accepted for o in outcomes)
        flights.append(k)
    assert a.set_aside  # the flipped first cut was outweighed
    b = EvidenceLearner(fam, push_limit=3)
    b.restore(list(a.cuts), flights)
    assert a.theta.tobytes() == b.theta.tobytes() and a.set_aside == b.set_aside
    a.undo()
    b.restore(list(a.cuts), flights[:-1])
    assert a.theta.tobytes() == b.theta.tobytes()


def test_a_planted_wrong_cut_is_set_aside_and_theta_star_found():
    fam = cost_family("4d")
    cp, ev = Learner(fam), EvidenceLearner(fam, push_limit=3)
    for learner in (cp, ev):
        rng = np.random.default_rng(2)
        for k in range(25):
            learner.add_cuts([_central_cut(learner.theta, STAR, rng, flip=k == 0)])
    assert np.linalg.norm(ev.theta - STAR) < 0.3
    assert np.linalg.norm(cp.theta - STAR) > 1.0  # the hard cutting plane keeps the wrong cut
    assert 0 in ev.set_aside


def test_the_earlier_of_two_opposite_cuts_in_a_flight_is_overridden():
    fam = cost_family("4d")
    ev = EvidenceLearner(fam)
    n = np.array([0.0, 0.0, 1.0, 0.0])
    slip, repress = Hyperplane(-n, 0.0, (10,)), Hyperplane(n, 0.0, (14,))
    out = ev.add_cuts([repress, slip])
    assert [o.accepted for o in out] == [True, False] and "overridden" in out[1].reason
    assert ev.cuts == [repress]


def test_the_override_learner_is_the_cutting_plane_with_the_same_flight_override():
    from companion.core.robust import make_learner

    fam = cost_family("4d")
    cp, rb = Learner(fam), make_learner("override", fam)
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    for k in range(10):  # consistent flights: solve for solve the cutting plane
        cp.add_cuts([_central_cut(cp.theta, STAR, rng_a, step=k)])
        rb.add_cuts([_central_cut(rb.theta, STAR, rng_b, step=k)])
        assert cp.theta.tobytes() == rb.theta.tobytes()
    n = np.array([0.0, 0.0, 1.0, 0.0])
    theta_k = rb.theta
    out = rb.add_cuts([Hyperplane(-n, float(-n @ theta_k), (10,)), Hyperplane(n, float(n @ theta_k), (13,))])
    assert [o.accepted for o in out] == [False, True]  # the slip at step 10, re-pressed at 13
    assert rb.set_aside == ()  # nothing is ever set aside: the set-aside is off
