"""The resampling threshold of the Bayesian estimator: a cloud is resampled exactly when its effective sample
size (ESS) falls below half its particles (``resample_threshold = 0.5``, ESS < P/2), and left alone above.

The seam is the estimator's public ``update`` (what :class:`agents.core.agent_step.AgentCore` calls): a cloud
whose particles all sit on the reading's own position gets the same likelihood for every particle, so the
update's reweighting leaves the weights (and their ESS) as the test built them, and whether the cloud was
resampled is decided by the threshold alone. The weights are seeded draws mixed with uniform weights in the
proportion that puts their ESS a fraction of a particle above or below P/2 (found by bisection: the ESS of
the mix falls monotonically from P as the draws' share grows).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from agents.core.agent_step import AgentConfig, make_estimator
from agents.core.belief import Observations
from agents.core.particle_belief import DEFAULT_PARTICLES, ParticleBelief, ParticleState
from agents.core.range_bearing import RangeBearingNoise
from agents.core.resampling import effective_sample_size
from services.config.scenario import Scenario

NOISE = RangeBearingNoise.diagonal(0.5, 0.14)
P = DEFAULT_PARTICLES
HALF = P / 2  # the documented rule: resample when the ESS falls below half the particles
Z = np.array([1.2, 0.4])  # [m, rad]: the reading every update folds in
ODOM = np.array([[0.3, -0.2, 0.7]])  # [m, m, rad]: the robot's odometry pose
MARGIN = 0.25  # [particles]: how far above or below P/2 the built ESS lies (float32 weights move it by ~1e-4)


def ess_of(w: NDArray) -> float:
    """``1 / sum w^2`` of weights normalised here, in float64: the test's own ESS, independent of the code under test."""
    w = np.asarray(w, np.float64)
    w = w / w.sum()
    return float(1.0 / np.sum(w * w))


def weights_with_ess(target: float, seed: int) -> NDArray[np.float32]:
    """(P,) float32 weights summing to 1 whose ESS is ``target`` (to ~1e-4): seeded log-normal draws (ESS about
    P / e^2.25, far below P/2) mixed with uniform weights (ESS P), the draws' share found by bisection."""
    rng = np.random.default_rng(seed)
    draws = rng.lognormal(0.0, 1.5, P)
    draws /= draws.sum()
    uniform = np.full(P, 1.0 / P)
    assert ess_of(draws) < target < P  # the bisection brackets the target

    def ess(share: float) -> float:
        return ess_of(((1 - share) * uniform + share * draws).astype(np.float32))

    lo, hi = 0.0, 1.0  # ess(lo) > target > ess(hi)
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ess(mid) > target else (lo, mid)
    w = ((1 - lo) * uniform + lo * draws).astype(np.float32)
    w /= w.sum(dtype=np.float32)
    assert abs(ess_of(w) - target) < 1e-2, "the built weights miss their ESS"
    return w


def cloud_on_the_reading(pb: ParticleBelief, weights: list[NDArray[np.float32]]) -> ParticleState:
    """A state of one robot with one slot per entry of ``weights``: each cloud initialised by the update from the
    reading ``Z`` (a seeded draw), then every particle moved onto the reading's own position (so the next update's
    likelihood is the same for each) and given the built weights."""
    k = len(weights)
    state = pb.init_state(1, k)
    obs = Observations(np.zeros(k, np.intp), np.arange(k), np.tile(Z, (k, 1)))
    pb.update(state, obs, ODOM, 0.0, np.random.default_rng(7))
    assert state.initialized.all() and (state.resamples == 0).all()
    # the reading's position in the odometry frame: o + R(theta) [e cos a, e sin a]
    c, s = np.cos(ODOM[0, 2]), np.sin(ODOM[0, 2])
    px, py = Z[0] * np.cos(Z[1]), Z[0] * np.sin(Z[1])
    state.qx[0] = ODOM[0, 0] + c * px - s * py
    state.qy[0] = ODOM[0, 1] + s * px + c * py
    for slot, w in enumerate(weights):
        state.w[0, slot] = w
    return state


def update_again(pb: ParticleBelief, state: ParticleState) -> None:
    k = state.w.shape[1]
    pb.update(state, Observations(np.zeros(k, np.intp), np.arange(k), np.tile(Z, (k, 1))), ODOM, 1.0, np.random.default_rng(8))


ESTIMATORS = {
    # the defaults a robot's agent gets: the estimator's own, the agent configuration's, and a scenario's
    "ParticleBelief()": lambda: ParticleBelief(NOISE),
    "AgentConfig()": lambda: make_estimator(AgentConfig(noise=NOISE, controller="bayesian")),
    "Scenario()": lambda: make_estimator(Scenario().agent_config("bayesian")),  # what `swarm agent` builds from a scenario
}


@pytest.mark.parametrize("make", ESTIMATORS.values(), ids=ESTIMATORS.keys())
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_cloud_just_below_half_its_particles_is_resampled_and_one_just_above_is_not(make, seed: int) -> None:  # type: ignore[no-untyped-def]
    pb = make()
    assert pb.n_particles == P
    above = weights_with_ess(HALF + MARGIN, seed)
    below = weights_with_ess(HALF - MARGIN, seed + 100)
    # both in one update: the threshold is decided per cloud, not for the batch
    state = cloud_on_the_reading(pb, [above, below])
    update_again(pb, state)
    ess_after = [ess_of(w) for w in state.w[0]]
    assert state.resamples[0].tolist() == [0, 1], (
        f"resampling events per cloud {state.resamples[0].tolist()} for ESS {HALF + MARGIN:g} and {HALF - MARGIN:g} "
        f"of {P} particles: expected [0, 1] (resample below P/2 = {HALF:g} only)"
    )
    # the cloud above kept its weights (the update only renormalised them); the one below was reset to uniform
    np.testing.assert_allclose(state.w[0, 0], above, rtol=1e-5)
    np.testing.assert_allclose(state.w[0, 1], np.full(P, 1.0 / P), rtol=1e-6)
    assert ess_after[0] == pytest.approx(HALF + MARGIN, abs=0.01) and ess_after[1] == pytest.approx(P, rel=1e-5)


@pytest.mark.parametrize("make", ESTIMATORS.values(), ids=ESTIMATORS.keys())
@pytest.mark.parametrize("side", ["above", "below"])
def test_the_threshold_alone_decides_for_a_single_cloud(make, side: str) -> None:  # type: ignore[no-untyped-def]
    """One cloud at a time: every cloud of the update on the same side takes the estimator's all-rows path."""
    pb = make()
    target = HALF + MARGIN if side == "above" else HALF - MARGIN
    state = cloud_on_the_reading(pb, [weights_with_ess(target, 42)])
    update_again(pb, state)
    expected = 0 if side == "above" else 1
    assert int(state.resamples[0, 0]) == expected, (
        f"ESS {target:g} of {P} particles: {int(state.resamples[0, 0])} resampling events, expected {expected} (threshold P/2 = {HALF:g})"
    )


def test_a_uniform_cloud_is_never_resampled_and_a_collapsed_one_always_is() -> None:
    """The two ends of the scale (ESS P and ESS 1), far from the threshold whatever its exact value."""
    pb = ParticleBelief(NOISE)
    collapsed = np.zeros(P, np.float32)
    collapsed[17] = 1.0
    state = cloud_on_the_reading(pb, [np.full(P, 1.0 / P, np.float32), collapsed])
    update_again(pb, state)
    assert state.resamples[0].tolist() == [0, 1]


@pytest.mark.parametrize("k", [1, 7, P // 2 - 1, P // 2 + 1, P])
def test_effective_sample_size_of_k_equal_weights_is_k(k: int) -> None:
    """``1 / sum w^2``: k particles of weight 1/k (the rest 0) are worth k particles, in float32 as stored."""
    w = np.zeros((2, P), np.float32)
    w[0, :k] = 1.0 / k
    w[1, P - k :] = 1.0 / k  # the rows are independent
    np.testing.assert_allclose(effective_sample_size(w), [k, k], rtol=1e-6)
