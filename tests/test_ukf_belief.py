import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from agents.core.belief import Observations
from agents.core.geometry import wrap_angle
from agents.core.range_bearing import RangeBearingNoise, range_bearing, relative_position
from agents.core.ukf_belief import UnscentedBelief


def test_polar_update_equals_filterpy_ukf(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.5, 0.14)
    ukf = UnscentedBelief(noise, measurement="polar")
    for trial in range(5):
        odom = np.array([[*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi)]])
        st = ukf.init_state(1, 1)
        st.mean[0, 0] = rng.uniform(-2, 2, 2)
        a = rng.normal(size=(2, 2))
        st.cov[0, 0] = a @ a.T * 0.1 + 0.05 * np.eye(2)
        st.initialized[:] = True
        z = np.array([[rng.uniform(0.2, 2.0), rng.uniform(-np.pi, np.pi)]])

        def hx(q: np.ndarray) -> np.ndarray:
            c, s = np.cos(odom[0, 2]), np.sin(odom[0, 2])
            dx, dy = q[0] - odom[0, 0], q[1] - odom[0, 1]
            px, py = c * dx + s * dy, -s * dx + c * dy
            return np.array([np.hypot(px, py), np.arctan2(py, px)])

        def z_mean(sig: np.ndarray, wm: np.ndarray) -> np.ndarray:
            return np.array([sig[:, 0] @ wm, np.arctan2(np.sin(sig[:, 1]) @ wm, np.cos(sig[:, 1]) @ wm)])

        def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            d = a - b
            d[1] = wrap_angle(d[1])
            return d

        ref = UnscentedKalmanFilter(
            2, 2, 1.0, hx, lambda x, dt: x, MerweScaledSigmaPoints(2, 1.0, 2.0, 1.0), z_mean_fn=z_mean, residual_z=residual
        )
        ref.x, ref.P, ref.Q, ref.R = st.mean[0, 0].copy(), st.cov[0, 0].copy(), np.zeros((2, 2)), np.diag([0.25, 0.0196])
        ref.predict()
        ref.update(z[0])
        ukf.update(st, Observations(np.array([0]), np.array([0]), z), odom, 0.0, rng)
        np.testing.assert_allclose(st.mean[0, 0], ref.x, rtol=1e-10, atol=1e-12, err_msg=f"trial {trial}")
        np.testing.assert_allclose(st.cov[0, 0], ref.P, rtol=1e-9, atol=1e-12, err_msg=f"trial {trial}")


def test_cartesian_ukf_tracks_a_close_neighbour(rng: np.random.Generator) -> None:
    """Close range, large range noise: where the polar UKF breaks down, the converted-measurement one averages."""
    noise = RangeBearingNoise.diagonal(0.5, 0.14)
    me, other = np.array([0.0, 0.0, 0.3]), np.array([0.2, 0.15, 0.0])
    e, a = range_bearing(me, other)
    truth = np.array(relative_position(me, other))
    batch = 200
    ukf = UnscentedBelief(noise, walk_sigma=0.01)
    st = ukf.init_state(batch, 1)
    odom = np.tile(me, (batch, 1))
    first = None
    for k in range(20):
        ukf.predict(st, 2.0, rng)
        z = noise.observe(np.full(batch, e), np.full(batch, a), rng)
        ukf.update(st, Observations(np.arange(batch), np.zeros(batch, np.intp), z), odom, 2.0 * k, rng)
        err = np.linalg.norm(ukf.summary(st, odom, 2.0 * k).mean[:, 0] - truth, axis=-1)
        first = err if first is None else first
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(err) < 0.5 * rms(first)
    assert rms(err) < 0.2
