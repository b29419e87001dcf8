import numpy as np

from agents.core.belief import Moments
from agents.core.control_laws import Gains, cyclic_pursuit, formation, rendezvous, square_offsets


def _moments(points: list[tuple[float, float]], valid: list[bool] | None = None) -> Moments:
    p = np.array(points, dtype=float)[None]
    e = np.hypot(p[..., 0], p[..., 1])
    v = np.ones(e.shape, bool) if valid is None else np.array(valid)[None]
    return Moments(px=p[..., 0], py=p[..., 1], cos_a=p[..., 0] / e, sin_a=p[..., 1] / e, valid=v)


def test_rendezvous_by_hand() -> None:
    # neighbours at (1, 0) and (0, 2): u = 0.5 * (1 + 0) = 0.5, omega = 2 * (0 + 1) = 2
    u, w = rendezvous(_moments([(1.0, 0.0), (0.0, 2.0)]), Gains())
    np.testing.assert_allclose([u[0], w[0]], [0.5, 2.0])
    # (3, 4): e cos a = 3, sin a = 0.8; (-1, -1): -1, -1/sqrt 2; gains 0.5 / 2
    u, w = rendezvous(_moments([(3.0, 4.0), (-1.0, -1.0)]), Gains())
    np.testing.assert_allclose([u[0], w[0]], [0.5 * 2.0, 2 * (0.8 - 1 / np.sqrt(2))])


def test_invalid_slots_do_not_count_and_a_blind_robot_stops() -> None:
    u, w = rendezvous(_moments([(3.0, 4.0), (-1.0, -1.0)], [True, False]), Gains(1.0, 1.0))
    np.testing.assert_allclose([u[0], w[0]], [3.0, 0.8])
    u, w = rendezvous(_moments([(3.0, 4.0)], [False]), Gains())
    assert u[0] == 0.0 and w[0] == 0.0


def test_formation_holds_at_the_desired_distance() -> None:
    m = _moments([(0.6, 0.0), (0.0, 0.3)])
    u, w = formation(m, np.array([[0.6, 0.3]]), Gains())
    np.testing.assert_allclose([u[0], w[0]], [0.0, 0.0], atol=1e-15)
    # too close to a neighbour straight ahead: back off, no turn
    u, w = formation(_moments([(0.2, 0.0)]), np.array([[0.6]]), Gains())
    np.testing.assert_allclose([u[0], w[0]], [0.5 * (0.2 - 0.6), 0.0], atol=1e-15)
    # too close, neighbour on the left: turn right (away)
    _, w = formation(_moments([(0.0, 0.2)]), np.array([[0.6]]), Gains())
    assert w[0] < 0


def test_cyclic_pursuit_bearing_offset() -> None:
    beta = 0.5
    m = _moments([(np.cos(beta), np.sin(beta))])  # target exactly at the offset bearing: no turn
    u, w = cyclic_pursuit(m, Gains(), beta)
    np.testing.assert_allclose([u[0], w[0]], [0.5 * np.cos(beta), 0.0], atol=1e-15)


def test_square_offsets_have_the_diagonal() -> None:
    off = square_offsets(4, 0.6)
    d = np.linalg.norm(off[:, None] - off[None], axis=-1)
    np.testing.assert_allclose(d.max(), 0.6)
    np.testing.assert_allclose(np.sort(d[0])[1:], [0.6 / np.sqrt(2), 0.6 / np.sqrt(2), 0.6])


def test_rendezvous_ignores_a_stale_joint_pair() -> None:
    """``Moments.px_sin_a`` is used only while it holds exactly ``px`` and ``sin_a``: re-sliced moments that kept
    the old pair are summed from their own arrays."""
    from agents.core.belief import Moments

    r = np.random.default_rng(0).normal(size=(4, 3, 5))
    valid = np.ones((3, 5), bool)
    valid[0, 1] = False
    joint = Moments(px=r[0], py=r[3], cos_a=r[2], sin_a=r[1], valid=valid, px_sin_a=r[0:2])
    plain = Moments(px=r[0], py=r[3], cos_a=r[2], sin_a=r[1], valid=valid)
    for a, b in zip(rendezvous(joint, Gains()), rendezvous(plain, Gains())):
        np.testing.assert_array_equal(a, b)
    sliced = Moments(px=r[0][:, :3], py=r[3][:, :3], cos_a=r[2][:, :3], sin_a=r[1][:, :3], valid=valid[:, :3], px_sin_a=r[0:2])
    assert sliced.joint() is None
    u, w = rendezvous(sliced, Gains())
    np.testing.assert_allclose(u, Gains().k_u * np.where(valid[:, :3], r[0][:, :3], 0).sum(-1))
    np.testing.assert_allclose(w, Gains().k_omega * np.where(valid[:, :3], r[1][:, :3], 0).sum(-1))
    # moments laid out by an estimator, whose px is then rebound (re-sliced, replaced): the pair is no longer used
    for laid in (Moments.laid_out(r.copy(), valid), joint):
        assert laid.joint() is not None
        laid.px = laid.px * 2.0
        assert laid.joint() is None
        u, _ = rendezvous(laid, Gains())
        np.testing.assert_allclose(u, Gains().k_u * np.where(valid, 2.0 * r[0], 0).sum(-1))
    # a pair given anew (dataclasses.replace) is checked again; copies and pickles drop it (their px and px_sin_a
    # are separate arrays): the law then sums the moments' own arrays
    import copy
    import dataclasses
    import pickle

    laid = Moments.laid_out(r.copy(), valid)
    assert dataclasses.replace(laid, px_sin_a=np.zeros_like(r[0:2])).joint() is None
    assert dataclasses.replace(laid).joint() is not None
    for make in (copy.copy, copy.deepcopy, lambda m: pickle.loads(pickle.dumps(m))):
        twin = make(Moments.laid_out(r.copy(), valid))
        assert twin.joint() is None
        twin.px[...] = 0.0  # in place: a stale pair would still sum the old values
        u, _ = rendezvous(twin, Gains())
        assert not u.any()
