"""Real local Ray and Dask clusters (tiny: 2 CPUs, loopback only), no mocks.

- ``evaluate_certified_safety(..., executor="ray")`` gives the serial row (timing fields
  aside) for the same seeds, for a random policy behind the shield, the certified controller
  and an SB3 model behind the shield; ``sreach-evaluate --ray`` too;
- ``sreach_set(..., executor=...)`` runs on ``ray.util.multiprocessing.Pool`` and on a Dask
  ``LocalCluster``'s ``Client.get_executor()`` and gives the serial set.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # a local Ray binds to 127.0.0.1 only

import dask.distributed as distributed  # noqa: E402  (the 'distributed' extra: make venv installs it)
import ray  # noqa: E402

from agents import evaluate_certified_safety, train  # noqa: E402
from safety_filters.reach import circle_directions, sreach_set  # noqa: E402
from sreach_cli import evaluate as evaluate_cli  # noqa: E402
from sreach_gym.models import problems  # noqa: E402

ENV = "sreach_gym/CwhRendezvous-v0"
TIMING = ("wall_s", "shield_ms_per_step")


def _same_row(a, b):
    da, db = a.as_dict(), b.as_dict()
    for k in TIMING:
        da.pop(k), db.pop(k)
    assert da == db, {k: (da[k], db[k]) for k in da if da[k] != db[k]}




@pytest.fixture(scope="module")
def tiny_ppo():
    model = train(ENV, "ppo", total_timesteps=64, seed=0, n_steps=16, batch_size=64, tensorboard=False)
    yield model
    model.get_env().close()


def test_ray_evaluation_equals_serial(ray_cluster, tiny_ppo):
    cases = [("random", "chance-open", 24), ("certified", None, 12), (tiny_ppo, "chance-open", 12)]
    for policy, shield, episodes in cases:
        kw = dict(shield=shield, episodes=episodes, seed=7, n_envs=4, keep_trajectories=2, warn=False)
        serial = evaluate_certified_safety(ENV, policy, **kw)
        remote = evaluate_certified_safety(ENV, policy, executor="ray", workers=2, **kw)
        _same_row(serial, remote)
        assert len(remote.trajectories) == 2 and all(np.array_equal(s, r) for s, r in
                                                      zip(serial.trajectories, remote.trajectories))
    assert serial.certificate_mean is not None and serial.intervention_rate is not None


def test_evaluate_cli_ray_flag(ray_cluster, capsys):
    argv = ["--policy", "random", "--shield", "none", "--episodes", "16", "--n-envs", "4", "--no-progress", "--json"]
    assert evaluate_cli.main(argv + ["--ray", "--workers", "2"]) == 0
    remote = json.loads(capsys.readouterr().out)
    assert evaluate_cli.main(argv) == 0
    serial = json.loads(capsys.readouterr().out)
    assert remote.pop("executor") == "ray" and serial.pop("executor") == "serial"
    for k in TIMING:
        remote.pop(k), serial.pop(k)
    assert remote == serial


def test_bad_executor_arguments():
    with pytest.raises(ValueError, match="executor: expected None, one of"):
        evaluate_certified_safety(ENV, "random", episodes=2, executor="spark")
    with pytest.raises(ValueError, match="ray_address: only used with executor='ray'"):
        evaluate_certified_safety(ENV, "random", episodes=2, ray_address="auto")
    with pytest.raises(ValueError, match="n_envs: expected a positive integer"):
        evaluate_certified_safety(ENV, "random", episodes=2, n_envs=0)


def _same_set(serial, other):
    assert other.status == serial.status == "ok" and "batch_errors" not in other.extra
    assert other.vertices.shape == serial.vertices.shape
    assert np.allclose(other.vertices, serial.vertices, atol=1e-9)
    assert np.allclose(other.vertex_bounds, serial.vertex_bounds, atol=1e-9)


def test_sreach_set_on_a_ray_pool(ray_cluster):
    from ray.util.multiprocessing import Pool

    prob = problems.double_integrator()
    serial = sreach_set(prob, 0.8, "chance-open", directions=circle_directions(4))
    with Pool(processes=2) as pool:
        res = sreach_set(prob, 0.8, "chance-open", directions=circle_directions(4), executor=pool)
    assert res.extra["executor"] == "Pool"
    _same_set(serial, res)


def test_sreach_set_on_a_dask_local_cluster():
    prob = problems.chain_of_integrators(2)
    serial = sreach_set(prob, 0.8, "chance-open", directions=circle_directions(4))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        res = sreach_set(prob, 0.8, "chance-open", directions=circle_directions(4), executor=client.get_executor())
    assert res.extra["executor"] == "ClientExecutor"
    _same_set(serial, res)
