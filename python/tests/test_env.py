"""TissueScan-v0 through real gymnasium, against real `tissue-scan serve` processes."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tissue_scan_gym
from tissue_scan_gym.env import TissueScanConnectionError, TissueScanEnv, TissueScanError, _find_server_binary

SMALL = dict(image_size=32)


def server_processes() -> int:
    """Running `tissue-scan serve` processes started by this test process."""
    out = subprocess.run(["ps", "-ww", "-o", "pid=,ppid=,args=", "-e"], capture_output=True, text=True).stdout
    return sum(1 for line in out.splitlines() if "tissue-scan serve" in line and line.split()[1] == str(os.getpid()))


@pytest.mark.parametrize("task", ["contour", "raster"])
def test_check_env_passes(task):
    env = gym.make("TissueScan-v0", task=task, render_mode="rgb_array", **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    # Tight bounds: depth is 0 or within the sensor's 7-30 cm, not [0, inf).
    assert not [w for w in caught if "infinity" in str(w.message)], [str(w.message) for w in caught]
    frame = env.unwrapped.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    env.close()


def test_both_ids_make_the_env_with_spaces_from_the_spec():
    for env_id in ["TissueScan-v0", "tissue_scan_gym:TissueScan-v0"]:
        env = gym.make(env_id, task="raster", tissue="all", image_size=48)
        assert env.spec.max_episode_steps == 150
        space = env.observation_space
        assert space["rgb"].shape == (48, 48, 3) and space["rgb"].dtype == np.uint8
        assert space["depth"].shape == (48, 48, 1) and space["depth"].high.max() == np.float32(0.3)
        assert space["position"].shape == (3,) and env.action_space.shape == (3,)
        obs, info = env.reset(seed=3)
        assert space.contains(obs)
        assert {"coverage", "penalty", "score", "e_mm", "reward_coverage", "reward_penalty", "is_success"} <= set(info)
        env.close()
    env = gym.make("TissueScan-v0", depth=False, **SMALL)
    assert "depth" not in env.observation_space.spaces
    env.close()


@pytest.mark.parametrize("mode", ["sync", "async", "vector_entry_point"])
def test_vector_envs_autoreset(mode):
    envs = gym.make_vec("TissueScan-v0", num_envs=4, vectorization_mode=mode, task="contour", **SMALL)
    envs.reset(seed=0)
    truncations = 0
    for _ in range(200):
        obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
        assert obs["rgb"].shape == (4, 32, 32, 3) and rewards.shape == (4,)
        truncations += int(truncated.sum())
    assert truncations >= 4, "contour episodes (100 steps) must have been truncated and auto-reset"
    envs.close()


def assert_same_step(native, sync, what):
    """Two (obs, ...) tuples of a vector step or reset are identical, infos and masks included."""
    for k, (a, b) in enumerate(zip(native, sync, strict=True)):
        if isinstance(a, dict):
            assert a.keys() == b.keys(), (what, k, a.keys() ^ b.keys())
            for key in a:
                if isinstance(a[key], np.ndarray):
                    assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, (what, key)
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{what}: {key}")
        else:
            assert a.dtype == b.dtype, (what, k)
            np.testing.assert_array_equal(a, b, err_msg=f"{what}: item {k}")


@pytest.mark.parametrize("backend", ["native", "grpc"])
def test_the_vector_env_matches_sync_vector_env(backend):
    # A 4-step limit (passed like gym.make's: the TimeLimit of sync, the simulator's for the
    # vector env) so that 10 steps cross two automatic resets, the second one unseeded.
    kwargs = dict(num_envs=3, task="raster", tissue="all", max_episode_steps=4, **SMALL)
    native = gym.make_vec("TissueScan-v0", vectorization_mode="vector_entry_point", backend=backend, **kwargs)
    sync = gym.make_vec("TissueScan-v0", vectorization_mode="sync", **kwargs)
    assert isinstance(native.unwrapped, tissue_scan_gym.TissueScanVectorEnv)
    assert native.observation_space == sync.observation_space and native.action_space == sync.action_space
    assert native.single_observation_space == sync.single_observation_space
    assert native.single_action_space == sync.single_action_space
    assert native.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"]
    obs, _ = native.reset(seed=21)
    assert native.observation_space.contains(obs)
    assert_same_step((obs, _), sync.reset(seed=21), "reset")
    rng = np.random.default_rng(0)
    resets = 0
    for t in range(10):
        actions = (obs["position"] + rng.uniform(-0.01, 0.01, (3, 3)) - [0, 0, 0.01]).astype(np.float32)
        step = native.step(actions)
        assert_same_step(step, sync.step(actions), f"step {t}")
        obs = step[0]
        resets += int((step[1] == 0).all() and (step[4]["step"] == 0).all())
    assert resets == 2
    # An unseeded reset continues each environment's generator, as the single ones do.
    assert_same_step(native.reset(), sync.reset(), "unseeded reset")
    assert_same_step(native.reset(seed=[5, None, 7]), sync.reset(seed=[5, None, 7]), "per-env seeds")
    with pytest.raises(ValueError, match="actions"):
        native.step(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="actions.*environment 1"):
        native.step(np.array([[0, 0, 0.1], [np.nan, 0, 0], [0, 0, 0.1]], np.float32))
    native.close()
    sync.close()
    assert server_processes() == 0


def test_uint16_depth_is_millimetres_in_its_space_and_passes_check_env():
    metres = gym.make("TissueScan-v0", task="raster", **SMALL)
    millimetres = gym.make("TissueScan-v0", task="raster", depth_dtype="uint16", **SMALL)
    space = millimetres.observation_space["depth"]
    assert space.dtype == np.uint16 and space.high.max() == 300
    check_env(millimetres.unwrapped)
    for seed in (2, 9):
        a, b = metres.reset(seed=seed)[0]["depth"], millimetres.reset(seed=seed)[0]["depth"]
        assert b.dtype == np.uint16 and space.contains(b) and b.max() > 0
        np.testing.assert_allclose(b, a * 1000.0, atol=0.5 + 1e-3)
    with pytest.raises(ValueError, match="depth_dtype"):
        gym.make("TissueScan-v0", depth_dtype="float16", **SMALL)
    metres.close()
    millimetres.close()


def test_same_seed_same_first_observation_and_rewards():
    a, b = (gym.make("TissueScan-v0", task="raster", **SMALL) for _ in range(2))
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])
    action = a.action_space.sample()
    ra, rb = a.step(action)[1], b.step(action)[1]
    assert ra == rb
    a.close()
    b.close()


def test_expert_through_python_scores_like_the_in_process_expert():
    seed = 4
    env = gym.make("TissueScan-v0", task="contour", tissue="liver", **SMALL)
    env.reset(seed=seed)
    total, info = 0.0, None
    while True:
        _, reward, terminated, truncated, info = env.step(env.unwrapped.expert_action())
        total += reward
        if terminated or truncated:
            break
    env.close()
    out = subprocess.run(
        [_find_server_binary(), "expert", "--task", "contour", "--tissue", "liver", "--episodes", "1", "--seed", str(seed), "--json"],
        capture_output=True, text=True, check=True,
    )
    in_process = json.loads(out.stdout)["mean_score"]
    assert info["score"] == pytest.approx(in_process, abs=1e-9)
    assert total == pytest.approx(info["score"], abs=1e-6)
    assert info["score"] > 90


def test_expert_chunk_labels_for_your_own_dagger():
    """A policy drives (never exactly the expert's action); the expert labels each visited state
    with its next K targets, the query changes nothing, and its own action moves it along."""
    env = gym.make("TissueScan-v0", task="raster", tissue="liver", **SMALL).unwrapped
    env.reset(seed=6)
    for _ in range(5):
        env.step(env.expert_action() + np.array([0.002, 0.0, 0.0], dtype=np.float32))
    chunk = env.expert_action(steps=5)
    assert chunk.shape == (5, 3) and chunk.dtype == np.float32
    np.testing.assert_array_equal(env.expert_action(steps=5), chunk)
    np.testing.assert_array_equal(env.expert_action(), chunk[0])
    env.step(chunk[0])
    np.testing.assert_array_equal(env.expert_action(steps=4), chunk[1:])
    for bad in (0, 1001, 2.5, True):
        with pytest.raises(ValueError, match="steps"):
            env.expert_action(steps=bad)
    env.close()


def test_bad_inputs_raise_documented_exceptions_and_the_env_survives():
    env = gym.make("TissueScan-v0", **SMALL)
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0.0, 0.1], dtype=np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="tissue"):
        env.reset(options={"tissue": "heart"})
    obs, _ = env.reset(seed=1)
    env.step(obs["position"])
    env.close()
    with pytest.raises(ValueError, match="task"):
        gym.make("TissueScan-v0", task="spiral", **SMALL)
    assert issubclass(TissueScanConnectionError, RuntimeError)
    with pytest.raises(TissueScanConnectionError, match="127.0.0.1:9"):
        TissueScanEnv(address="127.0.0.1:9", timeout=2)


def test_grpc_envs_of_one_process_share_one_server_closed_with_the_last():
    before = server_processes()
    assert before == 0
    native = gym.make("TissueScan-v0", **SMALL)
    assert server_processes() == 0, "the default backend runs in this process"
    native.close()
    envs = gym.make_vec("TissueScan-v0", num_envs=8, vectorization_mode="sync", backend="grpc", **SMALL)
    assert server_processes() == 1, "SyncVectorEnv(8) over gRPC: one server"
    envs.reset(seed=0)
    one = TissueScanEnv(backend="grpc", **SMALL)
    assert server_processes() == 1 and one.address == envs.envs[0].unwrapped.address
    envs.close()
    assert server_processes() == 1, "an env still uses it"
    one.reset(seed=1)
    one.close()
    assert server_processes() == 0


def test_render_modes():
    env = gym.make("TissueScan-v0", render_mode="rgbd_tuple", **SMALL)
    env.reset(seed=2)
    rgb, depth = env.render()
    assert rgb.shape == (32, 32, 3) and depth.shape == (32, 32)
    env.close()
    with pytest.raises(ValueError, match="render_mode"):
        TissueScanEnv(render_mode="human")


def test_committed_stubs_match_the_proto():
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    import generate_stubs

    package = pathlib.Path(tissue_scan_gym.__file__).parent / "_pb"
    with tempfile.TemporaryDirectory() as tmp:
        generate_stubs.generate(pathlib.Path(tmp))
        for name in ["env_pb2.py", "env_pb2_grpc.py"]:
            assert (pathlib.Path(tmp) / name).read_text() == (package / name).read_text(), f"{name} is stale: run python/generate_stubs.py"


def test_a_server_killed_mid_episode_is_a_clear_error_naming_it():
    env = TissueScanEnv(backend="grpc", **SMALL)
    env.reset(seed=4)
    env.step(env.action_space.sample())
    env._sim.connection.server.process.kill()
    env._sim.connection.server.process.wait()
    with pytest.raises(TissueScanError, match=env.address.replace(".", r"\.")):
        env.step(env.action_space.sample())
    env.close()


@pytest.mark.parametrize("mode", ["single", "sync", "vector"])
def test_the_bench_module_measures_each_python_path(mode):
    out = subprocess.run(
        [sys.executable, "-m", "tissue_scan_gym.bench", mode, "--image-size", "16", "--steps", "160", "--sessions", "2"],
        capture_output=True, text=True, timeout=300, cwd=pathlib.Path(tissue_scan_gym.__file__).parents[1],
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.splitlines()[-1])
    # 160 steps cross a raster episode's end (150): the resets are part of the timed loop.
    assert r["mode"] == mode and r["steps"] == 160 * (1 if mode == "single" else 2) and r["steps_per_s"] > 0


def test_a_hung_server_times_out_with_a_clear_error():
    env = TissueScanEnv(backend="grpc", timeout=1.5, **SMALL)
    env.reset(seed=4)
    process = env._sim.connection.server.process
    process.send_signal(signal.SIGSTOP)
    try:
        begin = time.monotonic()
        with pytest.raises(TissueScanConnectionError, match="(?i)deadline"):
            env.step(env.action_space.sample())
        assert time.monotonic() - begin < 5
    finally:
        process.send_signal(signal.SIGCONT)
    # The server answers again: the episode goes on.
    env.step(env.action_space.sample())
    env.close()
