import numpy as np
import pytest

from agents.core.range_bearing import (
    PAPER_MEASURED_COVARIANCE,
    RangeBearingNoise,
    check_finite_observation,
    range_bearing,
    relative_position,
)


def test_range_and_bearing_of_known_geometry() -> None:
    me = np.array([1.0, 1.0, np.pi / 2])  # facing +y
    other = np.array([0.0, 1.0, 0.0])  # one metre to the west = on my left
    e, a = range_bearing(me, other)
    assert np.isclose(e, 1.0) and np.isclose(a, np.pi / 2)
    px, py = relative_position(me, other)
    np.testing.assert_allclose([px, py], [0.0, 1.0], atol=1e-15)


def test_bearing_is_wrapped() -> None:
    me = np.array([0.0, 0.0, 3.0])
    other = np.array([-1.0, -0.1, 0.0])  # atan2 ~ -3.04, minus 3 rad -> -6.04 -> wraps to ~ +0.24
    _, a = range_bearing(me, other)
    assert -np.pi < a <= np.pi
    assert np.isclose(a, np.arctan2(-0.1, -1.0) - 3.0 + 2 * np.pi)


def test_noise_sample_covariance_matches_configuration(rng: np.random.Generator) -> None:
    for noise in (RangeBearingNoise.diagonal(0.5, 0.14), RangeBearingNoise.full([[0.04, 0.012], [0.012, 0.09]])):
        eps = noise.sample(rng, (200_000,))
        cov = np.cov(eps.T)
        np.testing.assert_allclose(cov, noise.covariance, rtol=0.02, atol=2e-4)
        np.testing.assert_allclose(eps.mean(axis=0), 0.0, atol=3e-3)


def test_paper_measured_covariance_is_usable() -> None:
    n = RangeBearingNoise.full(PAPER_MEASURED_COVARIANCE)
    np.testing.assert_allclose(n.chol @ n.chol.T, PAPER_MEASURED_COVARIANCE)


def test_observations_are_nonnegative_and_wrapped(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.5, 1.0)
    z = noise.observe(np.full(10_000, 0.1), np.full(10_000, 3.0), rng)
    assert np.all(z[:, 0] >= 0)
    assert np.all((z[:, 1] > -np.pi) & (z[:, 1] <= np.pi))


@pytest.mark.parametrize(
    "z, msg",
    [([[1.0, np.nan]], "non-finite"), ([[np.inf, 0.0]], "non-finite"), ([[-0.1, 0.0]], "negative range"), ([[1.0]], "shape")],
)
def test_bad_observations_are_refused(z: list, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        check_finite_observation(np.array(z))


def test_noise_configuration_is_checked() -> None:
    with pytest.raises(ValueError, match="positive definite"):
        RangeBearingNoise.full([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="> 0"):
        RangeBearingNoise.diagonal(0.0, 0.1)


def test_likelihood_wraps_bearing_and_folds_range() -> None:
    noise = RangeBearingNoise.diagonal(0.1, 0.1)
    z = np.array([1.0, np.pi - 0.01])
    # a particle at bearing -pi + 0.01 is 0.02 rad away, not 2 pi - 0.02
    near = noise.log_likelihood(z, np.array(1.0), np.array(-np.pi + 0.01))
    far = noise.log_likelihood(z, np.array(1.0), np.array(0.0))
    assert near > -0.5 * (0.02 / 0.1) ** 2 - 1e-9 and far < -400
    # folded range: a reading of 0.05 m is as likely from 0.05 m as from a true range of -0.05 (reflected)
    zc = np.array([0.05, 0.0])
    assert np.isclose(noise.log_likelihood(zc, np.array(0.0), np.array(0.0)), np.log(2) - 0.5 * 0.25, atol=1e-12)


@pytest.mark.parametrize("cov", [((0.25, 0.0), (0.0, 0.02)), ((0.0221, -0.0011), (-0.0011, 0.0196))])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_relative_likelihood_is_normalised_exp_of_log_likelihood(cov, dtype, rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.full(cov)
    for zr in (0.1, 0.5, 3.0):  # near: folded branch matters; far: skipped
        z = np.array([[zr, 0.3], [zr, -3.0]])
        e = rng.uniform(0.0, 4.0, (2, 300)).astype(dtype)
        a = rng.uniform(-np.pi, np.pi, (2, 300)).astype(dtype)
        ref = np.exp(noise.log_likelihood(z[:, None, :], e.astype(float), a.astype(float)))
        ref /= ref.max(axis=1, keepdims=True)
        got = noise.relative_likelihood(z[:, None, :], e, a)
        assert got.dtype == dtype
        got = got / got.max(axis=1, keepdims=True)
        np.testing.assert_allclose(got, ref, rtol=1e-4 if dtype == np.float32 else 1e-10, atol=1e-6)
