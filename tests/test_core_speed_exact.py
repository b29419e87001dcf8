"""The core's faster paths give the same numbers, bit for bit, as the straightforward code they replace.

Each reference below is the earlier, plainer implementation (kept here, not in the core): the blocked Box-Muller
and moments, the one-pass likelihood branches, the vectorised angle remainder, the sort-based grouping of events
by agent, the single-row resampling search and the fused rendezvous sums must not move a single bit, because a
robot's twist must be the one its own process (and the Monte Carlo engine) computes.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.core import particle_belief as pb
from agents.core.agent_step import AgentConfig, AgentCore
from agents.core.belief import Moments, Observations
from agents.core.control_laws import Gains, rendezvous
from agents.core.geometry import mod_two_pi
from agents.core.range_bearing import RangeBearingNoise
from agents.core.resampling import systematic


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


# ---------------------------------------------------------------- references (the plain versions)


def _box_muller_reference(out: np.ndarray, scale: np.float32 | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r, phi = out[0], out[1]
    np.negative(r, out=r)
    np.log1p(r, out=r)
    r *= scale
    np.sqrt(r, out=r)
    phi *= np.float32(2.0 * np.pi)
    s = np.sin(phi)
    np.cos(phi, out=phi)
    phi *= r
    s *= r
    r[...] = s
    return phi, r


def _relative_likelihood_reference(noise: RangeBearingNoise, z: np.ndarray, e: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    dt = e.dtype
    ze = z[..., 0].astype(dt)
    da = z[..., 1].astype(dt) - alpha
    da = np.pi - np.mod(np.pi - da, 2.0 * np.pi)
    de = ze - e
    a, b, d = noise._inv_scalars[dt.type]
    q = de * de
    q *= a * -0.5
    if b != 0:
        q -= b * de * da
    q -= (d * 0.5) * da * da
    t = a * e
    if b != 0:
        t -= b * da
    t *= ze * -2.0
    if t.max() <= -40.0:
        q -= q.max(axis=-1, keepdims=True)
        return np.exp(q, out=q)
    q2 = q + t
    top = np.maximum(q.max(axis=-1, keepdims=True), q2.max(axis=-1, keepdims=True))
    q -= top
    q2 -= top
    out = np.exp(q, out=q)
    out += np.exp(q2, out=q2)
    return out


def _systematic_reference(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    m, p = weights.shape
    positions = (rng.random((m, 1)) + np.arange(p)) / p
    cdf = np.cumsum(weights, axis=1, dtype=np.float64)
    cdf /= cdf[:, -1:]
    cdf[:, -1] = 1.0
    offset = np.arange(m, dtype=np.float64)[:, None]
    idx = np.searchsorted((cdf + offset).ravel(), (positions + offset).ravel(), side="right")
    idx = idx.reshape(m, -1) - (np.arange(m) * p)[:, None]
    return np.minimum(idx, p - 1)


# ---------------------------------------------------------------- the pieces


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_angle_remainder_is_numpys(dtype: type) -> None:
    rng = np.random.default_rng(0)
    two_pi = dtype(2.0 * np.pi)
    special = [0.0, -0.0, two_pi, -two_pi, 2 * two_pi, -2 * two_pi, np.nextafter(two_pi, 0), -np.nextafter(two_pi, 0), 1e-45, -1e-45, 1e30, -1e30]
    x = np.concatenate([rng.uniform(-20, 20, 200_000), rng.uniform(-7, 7, 200_000), special]).astype(dtype)
    np.testing.assert_array_equal(mod_two_pi(x).view(np.uint8), np.mod(x, 2.0 * np.pi).view(np.uint8))


def test_box_muller_is_the_plain_transform() -> None:
    rng = np.random.default_rng(1)
    for shape, scale in (((3, 512), np.float32(-0.00128)), ((5, 4, 37), (-np.linspace(0, 0.01, 5)).astype(np.float32)[:, None, None])):
        u = rng.random((2, *shape), dtype=np.float32)
        u[:, 0, :2] = 0.0  # zeros stay zeros
        ref = u.copy()
        x, y = pb.box_muller(u, scale)
        rx, ry = _box_muller_reference(ref, scale)
        assert _bits(x) == _bits(rx) and _bits(y) == _bits(ry)


@pytest.mark.parametrize("covariance", [((0.25, 0.0), (0.0, 0.0196)), ((0.0221, -0.0011), (-0.0011, 0.0196))])
def test_likelihood_is_the_plain_two_branch_formula(covariance: tuple) -> None:
    noise = RangeBearingNoise.full(np.array(covariance))
    rng = np.random.default_rng(2)
    for m, near in ((1, True), (6, True), (4, False)):
        z = np.stack([rng.uniform(0.05, 0.6) * np.ones(m) if near else rng.uniform(3, 5, m), rng.uniform(-np.pi, np.pi, m)], -1)[:, None, :]
        e = rng.uniform(0.0, 1.0 if near else 6.0, (m, 512)).astype(np.float32)
        alpha = rng.uniform(-np.pi, np.pi, (m, 512)).astype(np.float32)
        got = noise.relative_likelihood(z, e, alpha)
        assert got.shape == (m, 512) and got.dtype == np.float32
        assert _bits(got) == _bits(_relative_likelihood_reference(noise, z, e, alpha))


def test_events_grouped_by_agent_as_by_unique() -> None:
    rng = np.random.default_rng(3)
    for n in range(500):
        agents = rng.integers(0, rng.integers(1, 8), rng.integers(0, 12)).astype(np.intp)
        if n % 3 == 0:
            agents.sort()
        expected = [(int(a), np.flatnonzero(agents == a).tolist()) for a in np.unique(agents)]
        assert [(a, pos.tolist()) for a, pos in pb._by_agent(agents)] == expected


@pytest.mark.parametrize("m", [1, 3])
def test_systematic_resampling_is_the_plain_search(m: int) -> None:
    rng = np.random.default_rng(4)
    w = rng.dirichlet(np.ones(512) * 0.3, size=m).astype(np.float32)
    for seed in range(20):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        got, ref = systematic(w, a), _systematic_reference(w, b)
        assert got.dtype == ref.dtype and got.shape == ref.shape and np.array_equal(got, ref)
        assert a.bit_generator.state == b.bit_generator.state


# ---------------------------------------------------------------- whole steps


def _run(core: AgentCore, rngs: object, steps: int, seed: int) -> list[tuple[bytes, ...]]:
    """Step ``core`` on a seeded random schedule; every output and the particle state, as bytes."""
    g = np.random.default_rng(seed)
    a, k = core.slot_valid.shape
    odom = np.zeros((a, 3))
    out = []
    for n in range(steps):
        odom = odom + g.normal(0, 0.01, odom.shape)
        pairs = [(i, j) for i in range(a) for j in range(int(core.widths[i])) if n == 0 or g.random() < 0.12]
        ag = np.array([p[0] for p in pairs], np.intp)
        sl = np.array([p[1] for p in pairs], np.intp)
        z = np.stack([g.uniform(0.2, 1.5, len(pairs)), g.uniform(-np.pi, np.pi, len(pairs))], -1)
        o = core.step(0.064 * n, odom, Observations(ag, sl, z), rngs, want_belief=n % 5 == 0)  # type: ignore[arg-type]
        row = [_bits(o.u), _bits(o.omega), _bits(o.active), _bits(core.state.qx), _bits(core.state.qy), _bits(core.state.w)]
        if o.belief is not None:
            row += [_bits(o.belief.mean), _bits(o.belief.cov), _bits(o.belief.ess)]
        out.append(tuple(row))
    return out


@pytest.mark.parametrize("per_row", [False, True])
def test_blocking_the_batch_changes_no_number(per_row: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The block size only groups elementwise passes and per-slot sums: one row per block, odd blocks, one block."""
    cfg = AgentConfig(noise=RangeBearingNoise.diagonal(0.5, 0.14), particles=96)
    runs = []
    for block in (1, 700, 1 << 40):
        monkeypatch.setattr(pb, "BLOCK_PARTICLES", block)
        widths = [3, 1, 4, 0, 2, 4, 4] if per_row else None
        valid = np.arange(4)[None] < np.array(widths or [4] * 7)[:, None]
        core = AgentCore(cfg, valid, widths=widths)
        rngs = [np.random.default_rng([5, i]) for i in range(7)] if per_row else np.random.default_rng(5)
        runs.append(_run(core, rngs, 40, seed=6))
    assert runs[0] == runs[1] == runs[2]


def test_fused_rendezvous_sums_are_the_separate_ones() -> None:
    core = AgentCore(AgentConfig(noise=RangeBearingNoise.diagonal(0.5, 0.14), particles=64), np.ones((5, 50), bool))
    _run(core, np.random.default_rng(7), 3, seed=8)
    odom = np.random.default_rng(9).normal(0, 0.3, (5, 3))
    m = core.estimator.moments(core.state, odom, 0.2)
    assert m.px_sin_a is not None
    m.valid[1, ::3] = False
    plain = Moments(px=m.px.copy(), py=m.py, cos_a=m.cos_a, sin_a=m.sin_a.copy(), valid=m.valid)
    (u, w), (pu, pw) = rendezvous(m, Gains()), rendezvous(plain, Gains())
    assert _bits(u) == _bits(pu) and _bits(w) == _bits(pw)


def test_particle_positions_are_one_array_whose_halves_are_qx_and_qy() -> None:
    est = pb.ParticleBelief(RangeBearingNoise.diagonal(0.5, 0.14), n_particles=8)
    st = est.init_state(2, 3)
    assert st.q.shape == (2, 2, 3, 8) and st.q[0].base is st.q and st.qx.base is st.q and st.qy.base is st.q
    st.qy = np.ones((2, 3, 8), np.float32)  # rebound: joined again on use, the values kept
    assert np.array_equal(st.q[1], np.ones((2, 3, 8))) and st.qy.base is st.q
    core = AgentCore(AgentConfig(noise=RangeBearingNoise.diagonal(0.5, 0.14), particles=8), np.array([[True, True], [True, False]]), widths=[2, 1])
    core.step(0.0, np.zeros((2, 3)), Observations(np.array([0, 1]), np.array([1, 0]), np.array([[1.0, 0.2], [0.5, -0.1]])), [np.random.default_rng(i) for i in (1, 2)])
    before = core.state.qx[0, 1].copy()
    core.grow_row(1)
    core.grow_row(0)  # the batch widens: a fresh state, beliefs copied
    s = core.state
    assert s.qx.base is s.q and s.qy.base is s.q and np.array_equal(s.qx[0, 1], before)
