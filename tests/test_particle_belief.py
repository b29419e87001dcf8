import numpy as np
import pytest

from agents.core.belief import Observations
from agents.core.particle_belief import ParticleBelief, isotropic_gaussian_2d
from agents.core.range_bearing import RangeBearingNoise, range_bearing, relative_position
from agents.core.resampling import SCHEMES, effective_sample_size, systematic


def _observe_static(pf: ParticleBelief, noise: RangeBearingNoise, n_obs: int, rng: np.random.Generator, batch: int = 50):
    """A batch of robots at odometry pose (0.3, -0.2, 0.7) each watching a static neighbour at (1.5, 1.0).

    Returns the belief-mean error [m] after each observation, (n_obs, batch), and the state."""
    me = np.array([0.3, -0.2, 0.7])
    other = np.array([1.5, 1.0, 0.0])
    truth = np.array(relative_position(me, other))
    e, a = range_bearing(me, other)
    st = pf.init_state(batch, 1)
    odom = np.tile(me, (batch, 1))
    errs = []
    for k in range(n_obs):
        if k:
            pf.predict(st, 2.0, rng)
        z = noise.observe(np.full(batch, e), np.full(batch, a), rng)
        pf.update(st, Observations(np.arange(batch), np.zeros(batch, np.intp), z), odom, 2.0 * k, rng)
        s = pf.summary(st, odom, 2.0 * k)
        errs.append(np.linalg.norm(s.mean[:, 0] - truth, axis=-1))
    return np.array(errs), st


def test_error_shrinks_as_observations_arrive(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.5, 0.14)
    pf = ParticleBelief(noise, walk_sigma=0.02)
    errs, _ = _observe_static(pf, noise, 15, rng, batch=100)
    rms = np.sqrt((errs**2).mean(axis=1))
    assert rms[-1] < 0.5 * rms[0], rms
    # a single reading has ~0.5 m range error; after 15 the filter has averaged most of it out
    assert rms[-1] < 0.25


def test_converges_to_truth_as_noise_vanishes(rng: np.random.Generator) -> None:
    finals = []
    for s in (0.2, 0.05, 0.01):
        noise = RangeBearingNoise.diagonal(s, s)
        errs, _ = _observe_static(ParticleBelief(noise, walk_sigma=0.001), noise, 6, rng, batch=20)
        finals.append(np.sqrt((errs[-1] ** 2).mean()))
    assert finals[0] > finals[1] > finals[2]
    assert finals[2] < 0.01


def test_weights_stay_normalised_and_resampling_happens(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.05, 0.05)
    pf = ParticleBelief(noise, n_particles=256, walk_sigma=0.05)
    _, st = _observe_static(pf, noise, 5, rng, batch=10)
    np.testing.assert_allclose(st.w.sum(axis=-1), 1.0, rtol=1e-5)
    assert np.all(st.w >= 0)
    assert st.resamples.sum() > 0  # sharp likelihood vs spread prior: ESS drops, resampling fires
    s = pf.summary(st, np.tile([0.3, -0.2, 0.7], (10, 1)), 10.0)
    assert np.all((s.ess >= 1) & (s.ess <= 256 + 1e-6))
    assert np.all(np.linalg.eigvalsh(s.cov) >= -1e-12)


def test_first_observation_initialises_cloud_from_the_noise_model(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.3, 0.2)
    pf = ParticleBelief(noise, n_particles=20_000)
    st = pf.init_state(1, 2)
    odom = np.array([[0.0, 0.0, 0.0]])
    pf.update(st, Observations(np.array([0]), np.array([1]), np.array([[2.0, 0.0]])), odom, 0.0, rng)
    assert st.initialized.tolist() == [[False, True]]
    s = pf.summary(st, odom, 0.0)
    np.testing.assert_allclose(s.mean[0, 1], [2.0 * np.exp(-0.02), 0.0], atol=0.01)  # E[e cos a] = e exp(-s_a^2/2)
    np.testing.assert_allclose(np.sqrt(np.diag(s.cov[0, 1])), [0.3, 0.4], rtol=0.05)  # lateral: e * s_a
    assert not s.valid[0, 0] and s.valid[0, 1]


def test_prediction_is_isotropic_random_walk(rng: np.random.Generator) -> None:
    a, b = isotropic_gaussian_2d(rng, (400_000,), 0.3)
    assert a.dtype == np.float32
    np.testing.assert_allclose(np.cov(np.stack([a, b])), 0.09 * np.eye(2), atol=0.002)
    # Gaussian tails, not just the right variance
    assert abs(np.mean(np.abs(a) < 0.3) - 0.6827) < 0.005


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_resampling_uses_injected_generator_and_tolerates_rounding(scheme: str) -> None:
    w = np.full((3, 1000), 1.0 / 1000) * (1 - 1e-7)  # sums to slightly less than 1: filterpy raises IndexError here
    w[:, -1] += 1e-4
    i1 = SCHEMES[scheme](w, np.random.default_rng(7))
    i2 = SCHEMES[scheme](w, np.random.default_rng(7))
    i3 = SCHEMES[scheme](w, np.random.default_rng(8))
    assert np.array_equal(i1, i2) and not np.array_equal(i1, i3)
    assert i1.min() >= 0 and i1.max() <= 999


def test_systematic_resampling_counts_are_floor_or_ceil(rng: np.random.Generator) -> None:
    w = rng.dirichlet(np.ones(64), size=5)
    idx = systematic(w, rng)
    for r in range(5):
        counts = np.bincount(idx[r], minlength=64)
        expect = 64 * w[r]
        assert np.all(counts >= np.floor(expect) - 1e-9) and np.all(counts <= np.ceil(expect) + 1e-9)
    assert np.allclose(effective_sample_size(np.full((2, 10), 0.1)), 10)


def test_a_cloud_with_no_weight_left_restarts_from_the_reading(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.1, 0.1)
    pf = ParticleBelief(noise, n_particles=128)
    st = pf.init_state(1, 1)
    odom = np.zeros((1, 3))
    obs = Observations(np.array([0]), np.array([0]), np.array([[1.0, 0.0]]))
    pf.update(st, obs, odom, 0.0, rng)
    st.w[:] = 0.0  # every weight underflowed
    pf.update(st, Observations(np.array([0]), np.array([0]), np.array([[2.0, 0.0]])), odom, 2.0, rng)
    s = pf.summary(st, odom, 2.0)
    assert np.all(np.isfinite(s.mean)) and np.isclose(st.w.sum(), 1.0)
    np.testing.assert_allclose(s.mean[0, 0], [2.0, 0.0], atol=0.05)
