import numpy as np

from agents.core.geometry import wrap_angle
from agents.core.kinematics import KHEPERA3, Saturation, euler_step


def test_euler_step_moves_along_heading_then_turns() -> None:
    pose = np.array([[1.0, 2.0, np.pi / 2]])
    out = euler_step(pose, np.array([0.5]), np.array([1.0]), 0.1)
    np.testing.assert_allclose(out, [[1.0, 2.05, np.pi / 2 + 0.1]], atol=1e-15)


def test_wrap_angle_half_open_interval() -> None:
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 0.0, 7.0]))
    assert np.all(a > -np.pi) and np.all(a <= np.pi)
    np.testing.assert_allclose(a[:2], [np.pi, np.pi])
    np.testing.assert_allclose(a[5], 7.0 - 2 * np.pi)


def test_wheel_saturation_keeps_curvature() -> None:
    u, w = KHEPERA3.apply(np.array([1.0, 0.1]), np.array([2.0, 0.5]))
    assert np.isclose(u[0] + 0.5 * KHEPERA3.axle * w[0], KHEPERA3.max_speed)
    np.testing.assert_allclose(w[0] / u[0], 2.0)
    np.testing.assert_allclose([u[1], w[1]], [0.1, 0.5])
    assert Saturation().apply(np.array([5.0]), np.array([9.0]))[0][0] == 5.0


def test_separate_enforces_minimum_distance() -> None:
    from agents.core.kinematics import separate

    pose = np.array([[[0.0, 0.0, 0.0], [0.05, 0.0, 1.0], [2.0, 2.0, 0.0]]])
    out = separate(pose, 0.12)
    assert np.isclose(np.hypot(*(out[0, 1, :2] - out[0, 0, :2])), 0.12)
    np.testing.assert_allclose(out[0, 2], pose[0, 2])  # far robot untouched
    np.testing.assert_allclose(out[0, :, 2], pose[0, :, 2])  # headings untouched
    # symmetric push: the midpoint stays put
    np.testing.assert_allclose((out[0, 0, :2] + out[0, 1, :2]) / 2, [0.025, 0.0])


def test_euler_step_batch_matches_loop(rng: np.random.Generator) -> None:
    pose = rng.normal(size=(5, 4, 3))
    u, w = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    out = euler_step(pose, u, w, 0.064)
    for b in range(5):
        for i in range(4):
            x, y, th = pose[b, i]
            ref = [x + u[b, i] * np.cos(th) * 0.064, y + u[b, i] * np.sin(th) * 0.064, wrap_angle(th + w[b, i] * 0.064)]
            np.testing.assert_allclose(out[b, i], ref, atol=1e-14)
