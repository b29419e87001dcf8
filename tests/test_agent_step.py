import numpy as np
import pytest

from agents.core.agent_step import CONTROLLERS, AgentConfig, AgentCore
from agents.core.belief import Observations
from agents.core.range_bearing import RangeBearingNoise

NOISE = RangeBearingNoise.diagonal(0.15, 0.14)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_nan_and_bad_input_rejected_at_the_boundary(controller: str, rng: np.random.Generator) -> None:
    core = AgentCore(AgentConfig(noise=NOISE, controller=controller, particles=64), np.ones((1, 3), bool))
    odom = np.zeros((1, 3))
    good = Observations(np.array([0]), np.array([1]), np.array([[1.0, 0.5]]))
    core.step(0.0, odom, good, rng)
    before = {k: np.copy(v) for k, v in vars(core.state).items() if isinstance(v, np.ndarray)}
    for z, msg in (([[np.nan, 0.0]], "non-finite"), ([[1.0, np.inf]], "non-finite"), ([[-1.0, 0.0]], "negative range")):
        with pytest.raises(ValueError, match=msg):
            core.step(0.064, odom, Observations(np.array([0]), np.array([0]), np.array(z)), rng)
    with pytest.raises(ValueError, match="non-finite odometry"):
        core.step(0.064, np.array([[0.0, np.nan, 0.0]]), Observations.empty(), rng)
    with pytest.raises(ValueError, match=r"odom must have shape \(1, 3\)"):
        core.step(0.064, np.zeros((2, 3)), Observations.empty(), rng)
    for k, v in before.items():  # nothing was half-applied
        np.testing.assert_array_equal(getattr(core.state, k), v, err_msg=k)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_step_returns_twist_and_belief(controller: str, rng: np.random.Generator) -> None:
    core = AgentCore(AgentConfig(noise=NOISE, controller=controller, particles=256), np.ones((2, 2), bool))
    odom = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, np.pi]])
    obs = Observations(np.array([0, 1]), np.array([0, 1]), np.array([[1.0, 0.0], [2.0, np.pi / 2]]))
    out = core.step(0.0, odom, obs, rng, want_belief=True)
    assert out.u.shape == (2,) and out.omega.shape == (2,)
    assert out.belief is not None
    assert out.belief.valid.tolist() == [[True, False], [False, True]]
    # robot 0 sees a neighbour 1 m dead ahead: drive forward, hardly turn
    assert out.u[0] > 0.3 and abs(out.omega[0]) < 0.5
    # robot 1 sees one 2 m to its left: turn left
    assert out.omega[1] > 0.5
    np.testing.assert_allclose(out.belief.mean[0, 0], [1.0, 0.0], atol=0.1)
    np.testing.assert_allclose(out.belief.mean[1, 1], [0.0, 2.0], atol=0.3)


def test_basic_stop_and_go_stops_after_max_obs_age(rng: np.random.Generator) -> None:
    core = AgentCore(AgentConfig(noise=NOISE, controller="basic"), np.ones((1, 1), bool))
    odom = np.zeros((1, 3))
    out = core.step(0.0, odom, Observations(np.array([0]), np.array([0]), np.array([[1.0, 0.2]])), rng)
    assert out.u[0] > 0
    assert core.step(2.0, odom, Observations.empty(), rng).u[0] > 0
    stopped = core.step(2.1, odom, Observations.empty(), rng)
    assert stopped.u[0] == 0.0 and stopped.omega[0] == 0.0


def test_motion_estimator_compensates_own_motion(rng: np.random.Generator) -> None:
    core = AgentCore(AgentConfig(noise=NOISE, controller="motion"), np.ones((1, 1), bool))
    core.step(0.0, np.zeros((1, 3)), Observations(np.array([0]), np.array([0]), np.array([[1.0, 0.0]])), rng)
    # the robot drove 0.4 m forward and turned left by 90 degrees: the neighbour is now 0.6 m to its right
    out = core.step(1.0, np.array([[0.4, 0.0, np.pi / 2]]), Observations.empty(), rng, want_belief=True)
    assert out.belief is not None
    np.testing.assert_allclose(out.belief.mean[0, 0], [0.0, -0.6], atol=1e-12)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_add_slots_keeps_existing_beliefs(controller: str) -> None:
    rng = np.random.default_rng(3)
    core = AgentCore(AgentConfig(noise=NOISE, controller=controller, particles=64), np.ones((1, 1), bool))
    odom = np.zeros((1, 3))
    core.step(0.0, odom, Observations(np.array([0]), np.array([0]), np.array([[1.0, 0.5]])), rng)
    before = core.step(0.064, odom, Observations.empty(), np.random.default_rng(9), want_belief=True).belief
    core.add_slots(2)
    assert core.n_slots == 3
    after = core.estimator.summary(core.state, odom, 0.064)
    assert before is not None
    np.testing.assert_allclose(after.mean[0, 0], before.mean[0, 0], atol=0.05)
    assert after.valid.tolist() == [[True, False, False]]
    out = core.step(0.128, odom, Observations(np.array([0]), np.array([2]), np.array([[2.0, -0.5]])), rng, want_belief=True)
    assert out.belief is not None and out.belief.valid.tolist() == [[True, False, True]]


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_belief_after_the_step_is_the_steps_own(controller: str) -> None:
    """An agent publishes its twist first and asks for the belief after: the same numbers as ``want_belief``."""
    cfg = AgentConfig(noise=NOISE, controller=controller, particles=128)
    a, b = (AgentCore(cfg, np.ones((2, 3), bool)) for _ in range(2))
    ra, rb = np.random.default_rng(5), np.random.default_rng(5)
    odom = np.array([[0.1, -0.2, 0.3], [1.0, 1.0, -2.0]])
    for k in range(6):
        obs = Observations(np.array([0, 1]), np.array([k % 3, (k + 1) % 3]), np.array([[1.0 + 0.1 * k, 0.2], [2.0, -0.4]]))
        t = 0.064 * k
        with_belief = a.step(t, odom, obs, ra, want_belief=True)
        plain = b.step(t, odom, obs, rb)
        assert plain.belief is None
        later = b.belief(t, odom)
        assert with_belief.belief is not None
        for name in ("mean", "cov", "ess", "valid"):
            np.testing.assert_array_equal(getattr(later, name), getattr(with_belief.belief, name), err_msg=f"{name} at step {k}")
        odom = odom + np.array([0.02, 0.01, 0.05])
