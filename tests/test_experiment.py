"""The engine end to end: determinism, the paper's qualitative findings at reduced run counts."""

import msgspec
import numpy as np
import pytest

from services.offline.experiment import run_block, run_experiment
from services.config.scenario import PROFILES


def _small(name: str, **kw: object):
    return msgspec.structs.replace(PROFILES[name], **kw)


def test_same_seed_identical_other_seed_different() -> None:
    scn = _small("fig6b", runs=6, duration=8.0, controllers=["basic", "bayesian"])
    a = run_experiment(scn, jobs=1, block_runs=3)
    b = run_experiment(scn, jobs=1, block_runs=3)
    c = run_experiment(msgspec.structs.replace(scn, seed=1), jobs=1, block_runs=3)
    for ctrl in scn.controllers:
        diff = np.flatnonzero(np.any(a.rmse[ctrl] != b.rmse[ctrl], axis=0))
        assert diff.size == 0, f"{ctrl}: runs differ first at step {diff[:1]}"
        assert not np.array_equal(a.rmse[ctrl], c.rmse[ctrl])
    np.testing.assert_array_equal(a.trajectory["bayesian"], b.trajectory["bayesian"])


def test_numbers_do_not_depend_on_workers_or_on_the_other_controllers() -> None:
    scn = _small("fig6c", runs=4, duration=5.0, controllers=["motion", "bayesian"])
    both = run_experiment(scn, jobs=2, block_runs=2)
    alone = run_experiment(scn, controllers=["bayesian"], jobs=1, block_runs=2)
    np.testing.assert_array_equal(both.rmse["bayesian"], alone.rmse["bayesian"])


def test_controllers_share_initial_worlds() -> None:
    scn = _small("fig6b", runs=3, duration=1.0)
    res = run_experiment(scn, jobs=1, block_runs=3)
    first = {c: r[:, 0] for c, r in res.rmse.items()}
    np.testing.assert_array_equal(first["basic"], first["bayesian"])
    np.testing.assert_array_equal(first["basic"], first["motion"])


def test_fig4_stop_and_go() -> None:
    """Fig. 4: observations every 10 s. Without stop-and-go Basic does not converge in 60 s; with it, it does."""
    a = run_experiment(_small("fig4a", runs=40), jobs=1)
    b = run_experiment(_small("fig4b", runs=40), jobs=1)
    ra, rb = a.rmse["basic"].mean(axis=0), b.rmse["basic"].mean(axis=0)
    k10 = int(round(10 / 0.064))
    assert ra[-1] > 1.0 and ra[-1] > ra[k10], "without stop-and-go the swarm should not gather"
    assert rb[-1] < 0.35 and rb[-1] < 0.5 * rb[k10], "with stop-and-go the swarm should gather"


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["fig6b", "fig6c"])
def test_bayesian_beats_basic_in_the_paper_profiles(profile: str) -> None:
    res = run_experiment(_small(profile, runs=50), jobs=2)
    mean = {c: r.mean(axis=0) for c, r in res.rmse.items()}
    late = slice(int(round(30 / 0.064)), None)  # 30-60 s
    assert mean["bayesian"][late].mean() < mean["basic"][late].mean()
    assert mean["motion"][late].mean() < mean["basic"][late].mean()
    for c, m in mean.items():  # all three gather: well below the initial spread
        assert m[-1] < 0.5 * m[0], c


def test_block_records_trajectory_of_first_run() -> None:
    scn = _small("fig6b", runs=2, duration=2.0)
    blk = run_block(scn, 0, 2, "motion", keep_trajectory=True)
    assert blk.trajectory is not None and blk.trajectory.shape == (scn.steps + 1, 4, 3)
    from agents.core.world import pairwise_rmse

    np.testing.assert_allclose(pairwise_rmse(blk.trajectory), blk.rmse[0])


def test_pairwise_rmse_is_the_root_mean_square_over_every_pair() -> None:
    """The centroid form equals the definition (every pair's distance), for spread-out swarms, tight clusters far
    from the origin (where a naive sum of squares would cancel) and batches of runs."""
    from agents.core.world import pairwise_rmse

    rng = np.random.default_rng(3)
    for shape, scale, offset in (((5, 4, 3), 2.0, 0.0), ((3, 256, 3), 8.0, 0.0), ((4, 7, 3), 1e-4, 1e3), ((2, 3, 2, 3), 1.0, -5.0)):
        pose = offset + scale * rng.normal(size=shape)
        n = shape[-2]
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        d2 = np.stack([np.sum((pose[..., i, :2] - pose[..., j, :2]) ** 2, axis=-1) for i, j in pairs], axis=-1)
        np.testing.assert_allclose(pairwise_rmse(pose), np.sqrt(d2.mean(axis=-1)), rtol=1e-9)
    assert pairwise_rmse(np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 1.0]])) == 5.0


def test_formation_and_pursuit_profiles_behave() -> None:
    sq = run_experiment(_small("square", runs=10, duration=40.0), jobs=1)
    # converged square of diagonal 0.6: pair distances 4 x 0.424 and 2 x 0.6 -> RMSE sqrt((4*0.18+2*0.36)/6) = 0.49
    final = sq.rmse["bayesian"][:, -1]
    assert abs(np.median(final) - 0.49) < 0.1, final
    pur = run_experiment(_small("pursuit", runs=4, duration=40.0), jobs=1, keep_trajectory=True)
    tr = pur.trajectory["bayesian"]
    speed = np.linalg.norm(np.diff(tr[-100:, :, :2], axis=0), axis=-1).mean() / 0.064
    assert speed > 0.02, "cyclic pursuit keeps moving"
    assert np.median(pur.rmse["bayesian"][:, -1]) > 0.15, "the ring circles instead of collapsing to a point"
