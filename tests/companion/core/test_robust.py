"""Robust learners (companion/robust.py) on synthetic central cuts: interface, bit-exact restore,
trust weighting, and a single flipped cut that the hard cutting plane cannot recover from."""
import numpy as np
import pytest

from companion.core.cost import cost_family
from companion.core.hyperplane import Hyperplane
from companion.core.learner import Learner
from companion.core.robust import ConsensusLearner, ParticleLearner, make_learner
from companion.core.robust_base import lapse
from companion.core.robust_soft import SoftCentreLearner

def _robust(fam):
    return make_learner("robust", fam)


DESIGNS = (ParticleLearner, ConsensusLearner, SoftCentreLearner, _robust)


def _central_cut(theta_k, theta_star, rng, flip=False, trust=1.0):
    """A cut through theta_k whose half-space holds theta_star (or, flipped, excludes it)."""
    d = theta_star - theta_k
    n = -d / np.linalg.norm(d) + 0.3 * rng.standard_normal(len(d))
    n[-1] = 0.0  # leave the effort weight alone, as the sessions' cuts mostly do
    n /= np.linalg.norm(n)
    if flip:
        n = -n
    return Hyperplane(n, float(n @ theta_k), (0,), trust)


def _teach(learner, theta_star, rounds, flips=(), seed=0):
    rng = np.random.default_rng(seed)
    for k in range(rounds):
        learner.add_cuts([_central_cut(learner.theta, theta_star, rng, flip=k in flips)])
    return learner.theta


@pytest.mark.parametrize("design", DESIGNS)
def test_interface_and_bit_exact_restore(design):
    fam = cost_family("4d")
    a = design(fam)
    np.testing.assert_array_equal(a.theta, fam.omega0_centre)
    rng = np.random.default_rng(3)
    star = np.array([1.0, -2.0, 0.5, 0.25])
    flights = []
    for k in range(6):
        cuts = [_central_cut(a.theta, star, rng), _central_cut(a.theta, star, rng)]
        outcomes = a.add_cuts(cuts)
        assert all(o.accepted for o in outcomes)
        flights += [k, k]
    assert np.all(np.isfinite(a.theta)) and a.volume > 0
    b = design(fam)
    b.restore(list(a.cuts), flights)
    assert a.theta.tobytes() == b.theta.tobytes()
    # undo, then the journal's restore of the remaining cuts, agree to the bit
    a.undo()
    b.restore(list(a.cuts), flights[:-1])
    assert a.theta.tobytes() == b.theta.tobytes()
    a.reset()
    np.testing.assert_array_equal(a.theta, fam.omega0_centre)
    assert a.cuts == []


@pytest.mark.parametrize("design", DESIGNS)
def test_refuses_effort_only_and_malformed_cuts(design):
    learner = design(cost_family("4d"))
    assert not learner.add_cut(Hyperplane(np.array([0, 0, 0, 1.0]), 0.2)).accepted
    assert not learner.add_cut(Hyperplane(np.array([np.nan, 0, 0, 0]), 0.0)).accepted
    assert learner.cuts == []


def test_trust_sets_the_lapse():
    assert lapse(0.99) < lapse(0.55) <= 0.5
    assert lapse(1.0) == pytest.approx(0.05)


def test_trust_weighting_moves_theta_less():
    fam = cost_family("4d")
    moves = []
    for trust in (0.99, 0.55):
        learner = ParticleLearner(fam)
        learner.add_cut(Hyperplane(np.array([1.0, 0, 0, 0]), 0.0, (0,), trust))  # theta_1 <= 0
        moves.append(fam.omega0_centre[0] - learner.theta[0])
    assert moves[0] > moves[1] > 0


def test_single_flipped_first_cut_survived_where_the_cutting_plane_fails():
    fam = cost_family("4d")
    star = np.array([3.0, -4.0, 2.0, 0.25])
    hard = _teach(Learner(fam), star, 25, flips={0})
    soft = _teach(ParticleLearner(fam), star, 25, flips={0})
    assert np.linalg.norm(hard[:3] - star[:3]) > 1.0  # the wrong first cut keeps theta* out for good
    assert np.linalg.norm(soft[:3] - star[:3]) < np.linalg.norm(hard[:3] - star[:3])


def test_the_scale_free_prior_is_uniform_in_log_magnitude_on_the_sign_unknown_weights():
    from companion.core.robust import SCALE_FLOOR

    fam = cost_family("4d")  # theta_1..3 in [-8, 8] (sign unknown), effort in [0, 0.5]
    learner = make_learner("robust", fam)
    theta = learner._to_theta(learner._z)
    a, hi = SCALE_FLOOR, 8.0
    v = np.log1p(np.abs(theta[:, :3]) / a) / np.log1p(hi / a)  # the prior's CDF of |theta_i|: U(0, 1)
    assert np.all((v >= 0) & (v <= 1))
    for i in range(3):
        assert abs(np.median(v[:, i]) - 0.5) < 0.05 and abs(np.mean(theta[:, i] > 0) - 0.5) < 0.05
    # half the prior's mass lies within a * (sqrt(1 + hi / a) - 1) = 0.27 of zero, not within 4
    assert abs(np.median(np.abs(theta[:, 0])) - a * (np.sqrt(1 + hi / a) - 1)) < 0.1
    np.testing.assert_array_equal(theta[:, 3], 0.25)  # the effort weight is the cost's unit, held
    np.testing.assert_array_equal(learner.theta, fam.omega0_centre)


def test_the_robust_learner_finds_a_small_weight_in_fewer_cuts_than_the_cutting_plane():
    """theta* with |theta_3| ~ 0.03 in a box of +-8: the median of a scale-free posterior bisects
    log|theta_3|; the cutting plane's centre halves a 16-wide interval."""
    fam = cost_family("4d")
    star = np.array([-0.05, 0.0, 0.03, 0.25])

    def cuts_to_reach(learner, tol=0.02):
        for k in range(30):
            if abs(learner.theta[2] - star[2]) < tol:
                return k
            sign = 1.0 if learner.theta[2] > star[2] else -1.0
            n = np.array([0.0, 0.0, sign, 0.0])  # theta_3 <= theta_k,3 (or >=): the truth's side
            learner.add_cuts([Hyperplane(n, float(n @ learner.theta), (k,))])
        return 30

    fast, slow = cuts_to_reach(make_learner("robust", fam)), cuts_to_reach(Learner(fam))
    assert fast < slow and fast <= 5, (fast, slow)


def test_the_robust_learner_recovers_from_a_wrong_first_cut():
    fam = cost_family("4d")
    star = np.array([-0.05, 0.0, 0.03, 0.25])
    hard = _teach(Learner(fam), star, 20, flips={0})
    robust = _teach(make_learner("robust", fam), star, 20, flips={0})
    assert np.linalg.norm(robust[:3] - star[:3]) < 0.1
    assert np.linalg.norm(hard[:3] - star[:3]) > np.linalg.norm(robust[:3] - star[:3])


def test_a_silent_flight_flies_the_mean_then_posterior_draws_and_a_cut_returns_to_the_median():
    """A failed flight without a cut: the same theta would fly the same plan to the same silence."""
    fam = cost_family("4d")
    rng = np.random.default_rng(5)
    star = np.array([-0.05, 0.0, 0.03, 0.25])
    live = make_learner("robust", fam)
    for k in range(3):
        live.add_cuts([_central_cut(live.theta, star, rng)])
    median = live.theta
    np.testing.assert_array_equal(median, live._to_theta(np.median(live._z, axis=0)))
    live.silent_flight()
    np.testing.assert_array_equal(live.theta, live._to_theta(live._z.mean(axis=0)))
    assert not np.array_equal(live.theta, median)
    particles = live._to_theta(live._z)
    draws = []
    for s in (2, 3, 4):
        live.silent_flight()
        draws.append(live.theta)
        assert np.any(np.all(particles == draws[-1], axis=1)), "a draw is one of the posterior's particles"
    assert len({d.tobytes() for d in draws}) > 1, "each silent flight draws again"
    # the journal's restore with the count gives the same theta, to the bit
    fresh = make_learner("robust", fam)
    fresh.restore(list(live.cuts), [0, 1, 2], silent=4)
    assert fresh.theta.tobytes() == live.theta.tobytes()
    # a cut clears the count: theta is the posterior's median again
    live.add_cuts([_central_cut(live.theta, star, rng)])
    assert live.silent == 0
    np.testing.assert_array_equal(live.theta, live._to_theta(np.median(live._z, axis=0)))


def test_the_cutting_plane_does_not_move_for_a_silent_flight_and_restore_refuses_a_bad_count():
    fam = cost_family("4d")
    rng = np.random.default_rng(1)
    star = np.array([1.0, -2.0, 0.5, 0.25])
    hard = Learner(fam)
    hard.add_cuts([_central_cut(hard.theta, star, rng)])
    before = hard.theta.tobytes()
    hard.silent_flight()
    assert hard.theta.tobytes() == before
    robust = make_learner("robust", fam)
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="silent"):
            robust.restore([], [], silent=bad)


def test_the_scale_free_prior_is_log_uniform_on_the_7d_quadratic_weights_and_uniform_on_effort():
    from companion.core.robust import SCALE_FLOOR

    fam = cost_family("7d")  # [rx^2, rx, ry^2, ry, rz^2, rz, |u|^2]: quadratic in [0, 1], linear in [-8, 8]
    theta = make_learner("robust", fam)._to_theta(make_learner("robust", fam)._z)
    a = SCALE_FLOOR
    for i, hi in ((0, 1.0), (2, 1.0), (4, 1.0), (1, 8.0), (3, 8.0), (5, 8.0)):
        v = np.log1p(np.abs(theta[:, i]) / a) / np.log1p(hi / a)
        assert np.all((v >= 0) & (v <= 1)) and abs(np.median(v) - 0.5) < 0.05, i
    for i in (0, 2, 4):
        assert np.all(theta[:, i] >= 0)
    np.testing.assert_array_equal(theta[:, 6], 0.25)  # the effort weight is the unit, held


def test_the_robust_learner_holds_the_effort_weight_as_the_unit_and_its_volume_is_the_state_weights():
    fam = cost_family("4d")
    star = np.array([-0.05, 0.0, 0.03, 0.25])
    learner = make_learner("robust", fam)
    volumes = [learner.volume]
    for k in range(6):
        n = np.array([0.3, -0.2, 0.9, -0.4])  # an effort component, as the late presses' cuts have
        n *= 1.0 if learner.theta[2] > star[2] else -1.0
        learner.add_cuts([Hyperplane(n, float(n @ learner.theta), (k,))])
        assert learner.theta[3] == 0.25
        volumes.append(learner.volume)
    assert all(np.isfinite(volumes)) and volumes[-1] > 0 and volumes[-1] < volumes[0]
    free = ParticleLearner(fam, prior="scale-free", estimator="median")  # without the unit: effort moves
    for k in range(6):
        n = np.array([0.3, -0.2, 0.9, -0.4]) * (1.0 if free.theta[2] > star[2] else -1.0)
        free.add_cuts([Hyperplane(n, float(n @ free.theta), (k,))])
    assert free.theta[3] != 0.25
