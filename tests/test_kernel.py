"""The compiled kernel (agents/core/kernel.py, agents/core/kernel_rs): what it computes against float64 and against the
numpy reference, the same bits on every instruction set, the same bits in a batch as alone and over the bus as in
process, and clear errors when it is asked for and not there."""

from __future__ import annotations

import os
import pickle
import threading
from pathlib import Path
from types import ModuleType

import msgspec
import numpy as np
import pytest

from agents.core import kernel as kernels
from agents.core import particle_belief as pb
from agents.core.range_bearing import RangeBearingNoise

NOISE = RangeBearingNoise.diagonal(0.3, 0.2)


def _compiled() -> ModuleType:
    """The built kernel; skip without it, but fail under CI=true (CI has cargo: the install builds it)."""
    module = kernels.compiled_module()
    if module is not None:
        return module
    reason = "the compiled kernel is not built (pip install with cargo on PATH: make .venv/.installed)"
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)


def _ulps(err: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return err / np.spacing(np.abs(truth).astype(np.float32)).astype(np.float64)


def test_walk_is_the_box_muller_step_within_4_ulp_of_float64_and_moves_only_rows_with_a_scale() -> None:
    k = _compiled()
    rng = np.random.default_rng(11)
    n = 1 << 18
    uni = rng.random((2, 3, n), dtype=np.float32)
    uni[:, 0, :3] = [[0.0, np.float32(1 - 2**-24), 0.5], [0.0, np.float32(1 - 2**-24), 0.75]]  # the ends of [0, 1)
    scale = np.array([-0.04, -0.5, 0.0], np.float32)  # sigma 0.14 m and 0.5 m; row 2 is not moved
    q0 = rng.normal(size=(2, 3, n)).astype(np.float32)
    q = q0.copy()
    k.walk(q, uni, scale)
    u = uni.astype(np.float64)
    rho = np.sqrt(scale[:, None].astype(np.float64) * np.log1p(-u[0]))
    step = np.stack([np.cos(2 * np.pi * u[1]) * rho, np.sin(2 * np.pi * u[1]) * rho])
    # the step alone (q = 0): within 4 ulp of its length rho of the float64 transform of the same uniforms (near a
    # zero of cos or sin, an ulp of the component itself is no measure)
    z = np.zeros_like(q0)
    k.walk(z, uni, scale)
    assert _ulps(np.abs(z - step), rho)[:, :2].max() <= 4.0
    assert (q[:, 2] == q0[:, 2]).all() and not z[:, 2].any()
    # the move is q + step, rounded once
    np.testing.assert_array_equal(q[:, :2], q0[:, :2] + z[:, :2])
    # and the numpy reference agrees within its own error (it rounds 2 pi u before cos and sin): 1e-6 of sigma
    ref = np.empty_like(uni[:, :2])
    pb._box_muller_into(uni[0, :2].copy(), uni[1, :2].copy(), ref, ref[0], ref[1], np.empty((2, n), np.float32), scale[:2, None])
    sigma = np.sqrt(-scale[:2, None] / 2)
    assert (np.abs(ref - z[:, :2]) / sigma).max() < 2e-6


def _rotated_reference(m: np.ndarray, th: np.ndarray) -> np.ndarray:
    """(4, A, K) float32 odometry-frame sums -> the robot frame as ParticleBelief's numpy reference rotates them."""
    from agents.core.geometry import rotate_pairs_to_local

    r = np.empty(m.shape)
    rotate_pairs_to_local(m.astype(np.float64), np.cos(th)[:, None], np.sin(th)[:, None], r[0::2], r[3::-2])
    return r


def test_moments_are_the_weighted_means_within_float32_error_and_as_numpy_computes_them() -> None:
    k = _compiled()
    rng = np.random.default_rng(12)
    for a, slots, p in [(1, 3, 512), (5, 7, 500), (2, 1, 3)]:  # 500 and 3: a tail shorter than the 8 lanes
        q = rng.normal(size=(2, a, slots, p)).astype(np.float32)
        w = rng.random((a, slots, p), dtype=np.float32)
        w /= w.sum(-1, keepdims=True)
        odom = rng.normal(size=(a, 3)) * [1, 1, 3]
        odom[0, :2] = q[:, 0, 0, 0]  # a particle exactly at the robot: |d| floored, no NaN
        o = odom[:, :2].T.astype(np.float32)
        got = k.moments(q, w, odom)
        assert got.shape == (4, a, slots) and got.dtype == np.float64 and np.isfinite(got).all()
        # float64 truth: the weighted mean offset and mean unit vector, rotated into the robot frame by R(-theta)
        d = q.astype(np.float64) - o.astype(np.float64)[:, :, None, None]
        unit = d / np.maximum(np.sqrt((d * d).sum(0)), 1e-9)
        local = np.einsum("akp,cakp->cak", w.astype(np.float64), np.concatenate([d, unit]))
        c, s = np.cos(odom[:, 2])[:, None], np.sin(odom[:, 2])[:, None]
        truth = np.stack([c * local[0] + s * local[1], c * local[3] - s * local[2], c * local[2] + s * local[3], c * local[1] - s * local[0]])
        assert np.abs(got - truth).max() < 1e-6
        # the numpy reference's float32 pass then its float64 rotation: within float32 error of the kernel's sums
        lb = np.empty((5, a, slots, p), np.float32)
        ref = pb._local_block(q, w, o[:, :, None, None], (lb[0:2], lb[2:4], lb[2], lb[3], lb[4], lb[:4]))
        assert np.abs(got - _rotated_reference(ref, odom[:, 2])).max() < 2e-6
        # and the rotation is the reference's own, bit for bit: at theta 0 the kernel's float32 sums come out as they are
        flat = odom.copy()
        flat[:, 2] = 0.0
        sums = k.moments(q, w, flat)[[0, 3, 2, 1]].astype(np.float32)  # dx, dy, unit x, unit y
        assert k.moments(q, w, odom).tobytes() == _rotated_reference(sums, odom[:, 2]).tobytes()


def test_the_kernel_refuses_arrays_of_the_wrong_shape_or_layout() -> None:
    k = _compiled()
    q = np.zeros((2, 2, 3, 8), np.float32)
    w = np.ones((2, 3, 8), np.float32)
    with pytest.raises(ValueError, match="expected"):
        k.moments(q, w[:1], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="contiguous"):
        k.moments(np.zeros((2, 2, 3, 16), np.float32)[..., ::2], w, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="expected"):
        k.walk(q, np.zeros((2, 2, 3, 4), np.float32), np.float32(-0.1))
    with pytest.raises(ValueError, match="expected"):
        k.walk(q, np.zeros_like(q), np.zeros(3, np.float32))  # a scale per row, for 3 rows of 2
    with pytest.raises(ValueError, match="contiguous"):
        k.walk(np.zeros((2, 2, 3, 16), np.float32)[..., ::2], np.zeros_like(q), np.float32(-0.1))
    # a refused call changes nothing: walk_moments checks the moments' arguments (shapes, contiguous clouds) before it walks
    uni = np.random.default_rng(0).random(q.shape, dtype=np.float32)
    for bad_w, bad_odom in ((w[:1], np.zeros((2, 3))), (w, np.zeros((3, 3))), (np.asfortranarray(w), np.zeros((2, 3)))):
        before = q.copy()
        with pytest.raises(ValueError):
            k.walk_moments(q, uni, np.float32(-0.1), bad_w, bad_odom)
        assert q.tobytes() == before.tobytes()
    # not borrowable: a read-only q, or the same array as q and w: ValueError, not rust-numpy's panic
    ro = q.copy()
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        k.walk(ro, uni, np.float32(-0.1))
    with pytest.raises(ValueError, match="passed twice"):
        k.walk_moments(q, uni, np.float32(-0.1), q[0], np.zeros((2, 3)))


def test_the_avx2_and_the_baseline_code_give_the_same_bits() -> None:
    k = _compiled()
    rng = np.random.default_rng(13)
    q0 = rng.normal(size=(2, 9, 3 * 500)).astype(np.float32)
    uni = rng.random((2, 9, 3 * 500), dtype=np.float32)
    scale = np.linspace(-0.3, 0.0, 9).astype(np.float32)
    w = rng.random((9, 3, 500), dtype=np.float32)
    odom = rng.normal(size=(9, 3))
    out = {}
    try:
        for baseline in (False, True):
            k.use_baseline(baseline)
            q = q0.copy()
            k.walk(q, uni, scale)
            out[baseline] = (q, k.moments(q.reshape(2, 9, 3, 500), w, odom), k.isa())
    finally:
        k.use_baseline(False)
    assert out[True][2] == "baseline"
    for a, b in zip(out[False][:2], out[True][:2]):
        assert a.tobytes() == b.tobytes()


def test_the_estimator_on_the_kernel_draws_the_same_numbers_and_agrees_with_numpy() -> None:
    _compiled()
    est = {k: pb.ParticleBelief(NOISE, n_particles=512, kernel=k) for k in kernels.KERNELS}
    states = {k: e.init_state(4, 3) for k, e in est.items()}
    rng0 = np.random.default_rng(5)
    q0 = rng0.normal(size=(2, 4, 3, 512)).astype(np.float32)
    odom = rng0.normal(size=(4, 3))
    gens = {k: np.random.default_rng(99) for k in kernels.KERNELS}
    for k, s in states.items():
        s.q[...] = q0
        est[k].predict(s, 0.064, gens[k])
        before = s.q.copy()
        assert (before != q0).all()
        # predict_rows: a row not stepping (dt 0), a narrow row (its padding is not moved) and two full ones
        est[k].predict_rows(s, np.array([0.064, 0.0, 0.128, 0.064]), [np.random.default_rng(i) for i in range(4)], np.array([3, 3, 1, 3]))
        assert (s.q[:, 1] == before[:, 1]).all() and (s.q[:, 2, 1:] == before[:, 2, 1:]).all()
        assert (s.q[:, [0, 3]] != before[:, [0, 3]]).all() and (s.q[:, 2, 0] != before[:, 2, 0]).all()
    a, b = states["numpy"], states["compiled"]
    assert gens["numpy"].random() == gens["compiled"].random()  # the same draws, consumed alike
    assert np.abs(a.q - b.q).max() < 1e-6
    ma, mb = est["numpy"].moments(a, odom, 1.0), est["compiled"].moments(b, odom, 1.0)
    for f in ("px", "py", "cos_a", "sin_a"):
        x, y = getattr(ma, f), getattr(mb, f)
        assert x.shape == y.shape == (4, 3) and np.abs(x - y).max() < 1e-5
    # with the kernel the numbers do differ (by rounding): the kernel really ran
    assert a.q.tobytes() != b.q.tobytes()


@pytest.mark.parametrize("kernel", kernels.KERNELS)
def test_a_step_without_readings_in_one_call_is_the_prediction_then_the_moments_bit_for_bit(kernel: str) -> None:
    if kernel == "compiled":
        _compiled()
    est = pb.ParticleBelief(NOISE, n_particles=300, kernel=kernel)
    rng0 = np.random.default_rng(21)
    states = [est.init_state(3, 4) for _ in range(2)]
    q0 = rng0.normal(size=(2, 3, 4, 300)).astype(np.float32)
    w0 = rng0.random((3, 4, 300), dtype=np.float32)
    for s in states:
        s.q[...] = q0
        s.w[...] = w0 / w0.sum(-1, keepdims=True)
        s.initialized[...] = True
        s.t_obs[...] = 0.5
    odom = rng0.normal(size=(3, 3))
    gens = [np.random.default_rng(3), np.random.default_rng(3)]
    for dt in (0.064, 0.0, 0.128):  # dt 0: no walk, the moments alone
        est.predict(states[0], dt, gens[0])
        apart = est.moments(states[0], odom, 1.0)
        joint = est.predict_moments(states[1], dt, gens[1], odom, 1.0)
        assert states[0].q.tobytes() == states[1].q.tobytes()
        for f in ("px", "py", "cos_a", "sin_a", "valid"):
            assert getattr(apart, f).tobytes() == getattr(joint, f).tobytes(), f
        assert joint.joint() is not None
    assert gens[0].random() == gens[1].random()


def test_a_batch_on_the_kernel_still_equals_each_agent_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    _compiled()
    monkeypatch.setenv(kernels.ENV, "compiled")
    from tests.test_agent_host import test_a_batch_with_a_generator_per_row_equals_each_agent_alone as same_as_alone

    same_as_alone("bayesian", "rendezvous")


def test_asking_for_a_kernel_that_is_not_there_or_unknown_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernels, "compiled_module", lambda: None)
    with pytest.raises(kernels.KernelUnavailable, match="not built.*cargo"):
        pb.ParticleBelief(NOISE, kernel="compiled")
    monkeypatch.setenv(kernels.ENV, "compiled")
    with pytest.raises(kernels.KernelUnavailable):
        pb.ParticleBelief(NOISE)
    monkeypatch.setenv(kernels.ENV, "fast")
    with pytest.raises(ValueError, match="SWARM_KERNEL must be one of auto, numpy, compiled, got 'fast'"):
        pb.ParticleBelief(NOISE)
    monkeypatch.setenv(kernels.ENV, " NumPy ")
    assert pb.ParticleBelief(NOISE)._kernel is None
    assert kernels.describe() == "compiled kernel not built"
    # auto (the default) without the extension: the numpy reference
    monkeypatch.delenv(kernels.ENV)
    assert pb.ParticleBelief(NOISE)._kernel is None and kernels.active() == "numpy"


def test_auto_the_default_is_the_compiled_kernel_where_it_was_built(monkeypatch: pytest.MonkeyPatch) -> None:
    k = _compiled()
    monkeypatch.delenv(kernels.ENV, raising=False)
    assert pb.ParticleBelief(NOISE)._kernel is k and kernels.active() == "compiled"
    est = pb.ParticleBelief(NOISE)
    assert pickle.loads(pickle.dumps(est)).kernel == "compiled"  # by name: an experiment's workers get it
    monkeypatch.setenv(kernels.ENV, "auto")
    assert pb.ParticleBelief(NOISE)._kernel is k
    assert pb.ParticleBelief(NOISE, kernel="numpy")._kernel is None


def test_agent_processes_on_the_kernel_reproduce_the_in_process_run_bit_for_bit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SWARM_KERNEL reaches the agent hosts the launcher starts: the bus run equals the in-process run on the kernel,
    and both part from the numpy run (so the kernel ran in every process)."""
    _compiled()
    from services.config.scenario import PROFILES
    from services.launch.sim import LaunchSettings, launch
    from services.offline.experiment import run_single

    fig6b = PROFILES["fig6b"]
    scn = msgspec.structs.replace(fig6b, runs=1, duration=20.0, world=msgspec.structs.replace(fig6b.world, robots=6))
    monkeypatch.setenv(kernels.ENV, "numpy")
    ref_numpy = run_single(scn, "bayesian")
    monkeypatch.setenv(kernels.ENV, "compiled")
    res = launch(LaunchSettings(scenario=scn, controller="bayesian", out=tmp_path, agents_per_process=3), threading.Event())
    ref = run_single(scn, "bayesian")
    assert res.stats["missing_twists"] == 0
    assert np.abs(res.poses - ref).max() <= 1e-12
    assert np.abs(ref - ref_numpy).max() > 1e-9


def test_a_run_names_its_kernel_and_a_bad_swarm_kernel_stops_it_before_any_process_starts(tmp_path: Path) -> None:
    import subprocess
    import sys

    def swarm(*args: str, kernel: str) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, kernels.ENV: kernel, "MPLBACKEND": "Agg"}
        return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)

    bad = swarm("sim", "--duration", "1", "--out", "sim", "--quiet", kernel="fast")
    assert bad.returncode == 2 and "SWARM_KERNEL must be one of auto, numpy, compiled, got 'fast'" in bad.stderr
    assert "Traceback" not in bad.stderr and not list(tmp_path.glob("sim/*"))  # nothing run, nothing written
    ok = swarm("experiment", "fig6b", "--runs", "2", "--duration", "1", "--out", "e", "--quiet", kernel="numpy")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.splitlines()[0].endswith("; seed 0; filter kernel numpy")
