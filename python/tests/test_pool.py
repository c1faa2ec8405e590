"""EnvPool's asynchronous execution (``TissueScanEnvPool``): whatever order the environments
finish in, each one's episodes are those it has in the vector environment for the same seeds and
actions; bad use raises a clear error."""
import numpy as np
import pytest

import tissue_scan_gym
from tissue_scan_gym import TissueScanError

KWARGS = dict(task="raster", tissue="all", image_size=32, max_episode_steps=6)


def policy(observation_position: np.ndarray, env: int, t: int) -> np.ndarray:
    """Each environment's own scripted motion from its own observation."""
    return (observation_position + np.float32([0.002 * np.cos(env + t), 0.002 * np.sin(env + t), -0.003])).astype(np.float32)


def trajectories(steps: list, num_envs: int) -> list[list]:
    """Per environment, its (observation, reward, terminated, truncated, episode seed) in order."""
    out = [[] for _ in range(num_envs)]
    for env, obs, reward, terminated, truncated, seed in steps:
        out[env].append((obs, reward, terminated, truncated, seed))
    return out


def test_each_environment_of_a_pool_in_batches_steps_as_in_the_vector_env():
    num_envs, steps_each = 4, 20
    vector = tissue_scan_gym.TissueScanVectorEnv(num_envs=num_envs, **KWARGS)
    obs, info = vector.reset(seed=11)
    recorded = [(i, {k: v[i] for k, v in obs.items()}, 0.0, False, False, info["episode_seed"][i]) for i in range(num_envs)]
    for t in range(steps_each):
        actions = np.stack([policy(obs["position"][i], i, t) for i in range(num_envs)])
        obs, rewards, terminated, truncated, info = vector.step(actions)
        for i in range(num_envs):
            o = {k: v[i] for k, v in obs.items()}
            recorded.append((i, o, rewards[i], terminated[i], truncated[i], info["episode_seed"][i]))
    vector.close()

    pool = tissue_scan_gym.TissueScanEnvPool(num_envs=num_envs, batch_size=2, **KWARGS)
    assert pool.action_space.shape == (2, 3) and pool.observation_space["position"].shape == (2, 3)
    pool.async_reset(seed=11)
    done = np.zeros(num_envs, dtype=int)
    seen, orders, in_flight = [], set(), num_envs
    while done.min() < steps_each + 1:
        # Batches of 2 while 2 are stepping: the last one to finish comes alone.
        obs, rewards, terminated, truncated, info = pool.recv(min(2, in_flight))
        ids = info["env_id"]
        orders.add(tuple(ids))
        for j, i in enumerate(ids):
            seen.append((i, {k: v[j] for k, v in obs.items()}, rewards[j], terminated[j], truncated[j], info["episode_seed"][j]))
        done[ids] += 1
        position = {int(i): obs["position"][j] for j, i in enumerate(ids)}
        going = [int(i) for i in ids if done[i] < steps_each + 1]
        if going:
            actions = np.stack([policy(position[i], i, done[i] - 1) for i in going])
            # A refused send (an id twice) moves nothing and draws no reset seed.
            with pytest.raises(ValueError, match="env_ids"):
                pool.send(np.concatenate([actions, actions[:1]]), going + going[:1])
            pool.send(actions, going)
        in_flight += len(going) - len(ids)
    pool.close()
    assert len(orders) > 1, "batches of different environments"
    expected, got = trajectories(recorded, num_envs), trajectories(seen, num_envs)
    for i in range(num_envs):
        assert len(got[i]) == len(expected[i]) == steps_each + 1
        assert sum(s[2] or s[3] for s in got[i]) >= 2, "episodes ended and the environment reset itself"
        for t, (g, e) in enumerate(zip(got[i], expected[i])):
            for key in e[0]:
                np.testing.assert_array_equal(g[0][key], e[0][key], err_msg=f"env {i} step {t} {key}")
            assert g[1:] == e[1:], (i, t, g[1:], e[1:])


def test_a_pool_of_whole_batches_steps_as_the_vector_env_in_id_order():
    vector = tissue_scan_gym.TissueScanVectorEnv(num_envs=3, **KWARGS)
    pool = tissue_scan_gym.TissueScanEnvPool(num_envs=3, **KWARGS)
    a, b = vector.reset(seed=4), pool.reset(seed=4)
    for key in a[0]:
        np.testing.assert_array_equal(a[0][key], b[0][key])
    np.testing.assert_array_equal(b[1]["env_id"], [0, 1, 2])
    obs = a[0]
    for t in range(8):
        actions = obs["position"] - np.float32([0, 0, 0.004])
        x, y = vector.step(actions), pool.step(actions)
        for key in x[0]:
            np.testing.assert_array_equal(x[0][key], y[0][key], err_msg=f"step {t} {key}")
        for u, v in zip(x[1:4], y[1:4]):
            np.testing.assert_array_equal(u, v)
        np.testing.assert_array_equal(x[4]["episode_seed"], y[4]["episode_seed"])
        obs = x[0]
    vector.close()
    pool.close()


def test_bad_use_of_a_pool_raises_a_clear_error():
    with pytest.raises(ValueError, match="batch_size"):
        tissue_scan_gym.TissueScanEnvPool(num_envs=2, batch_size=3, **KWARGS)
    pool = tissue_scan_gym.TissueScanEnvPool(num_envs=2, batch_size=1, **KWARGS)
    with pytest.raises(TissueScanError, match="reset"):
        pool.send(np.zeros((1, 3), np.float32), [0])
    pool.async_reset(seed=1)
    with pytest.raises(ValueError, match="env_ids"):
        pool.send(np.zeros((1, 3), np.float32), [0])  # still resetting: not received yet
    obs, *_, info = pool.recv()
    i = int(info["env_id"][0])
    with pytest.raises(ValueError, match="actions"):
        pool.send(np.zeros((2, 3), np.float32), [i])
    with pytest.raises(ValueError, match="env_id"):
        pool.send(np.zeros((1, 3), np.float32), [5])
    with pytest.raises(ValueError, match="actions"):
        pool.send(np.full((1, 3), np.nan, np.float32), [i])
    with pytest.raises(TissueScanError, match="batch_size == num_envs"):
        pool.step(np.zeros((2, 3), np.float32))
    pool.recv()
    with pytest.raises(ValueError, match="batch_size"):
        pool.recv()  # nothing in flight
    pool.close()
    with pytest.raises(TissueScanError, match="closed"):
        pool.recv()
