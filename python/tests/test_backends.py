"""The two backends of TissueScan-v0, the simulator in this process (native) and a server (gRPC),
give the same environment: spaces, observations, rewards, infos, renders, expert and errors."""
import multiprocessing

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tissue_scan_gym
from tissue_scan_gym.backend import NativeEnv, TissueScanError, env_config
from tissue_scan_gym.env import TissueScanEnv

TASKS = [
    dict(task="contour", tissue="liver"),
    dict(task="raster", tissue="kidney", depth_dtype="uint16"),
    dict(task="raster", tissue="all"),
    dict(task="contour", tissue="all", dynamic=True, depth=False),
]


def assert_same(a, b, what):
    if isinstance(a, (tuple, list)):
        assert len(a) == len(b), what
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{what}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), (what, a.keys() ^ b.keys())
        for key in a:
            assert_same(a[key], b[key], f"{what}.{key}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        assert a == b and type(a) is type(b), (what, a, b)


@pytest.mark.parametrize("kwargs", TASKS, ids=lambda k: "-".join(str(v) for v in k.values()))
def test_both_backends_step_alike(kwargs):
    native = TissueScanEnv(image_size=32, render_mode="rgb_array", **kwargs)
    remote = TissueScanEnv(image_size=32, render_mode="rgb_array", backend="grpc", **kwargs)
    assert native.backend == "native" and remote.backend == "grpc"
    assert native.observation_space == remote.observation_space and native.action_space == remote.action_space
    assert native.max_episode_steps == remote.max_episode_steps and native.metadata == remote.metadata
    rng = np.random.default_rng(3)
    for episode, seed in enumerate([5, None]):
        assert_same(native.reset(seed=seed), remote.reset(seed=seed), f"reset {episode}")
        for t in range(native.max_episode_steps if episode == 0 else 12):
            expert = native.expert_action()
            assert_same(expert, remote.expert_action(), f"expert {t}")
            assert_same(native.expert_action(steps=4), remote.expert_action(steps=4), f"expert chunk {t}")
            action = (expert + rng.normal(0, 0.002, 3)).astype(np.float32)
            assert_same(native.step(action), remote.step(action), f"episode {episode} step {t}")
        assert_same(native.render(), remote.render(), f"render {episode}")
    native.close()
    remote.close()


def test_bad_input_raises_the_same_error_on_both_backends():
    bad_configs = [dict(task="spiral"), dict(max_step=5.0), dict(image_size=5000), dict(depth_dtype="float16"), dict(augmentation=2.0)]
    for bad in bad_configs:
        messages = []
        for backend in ("native", "grpc"):
            with pytest.raises(ValueError) as caught:
                TissueScanEnv(backend=backend, **{**dict(image_size=32), **bad})
            messages.append(str(caught.value))
        assert messages[0] == messages[1], (bad, messages)
        assert next(iter(bad)) in messages[0], (bad, messages[0])
    envs = [TissueScanEnv(image_size=32, backend=b) for b in ("native", "grpc")]
    with pytest.raises(TissueScanError, match="reset"):
        envs[0].step(np.zeros(3, np.float32))
    with pytest.raises(TissueScanError, match="reset"):
        envs[1].step(np.zeros(3, np.float32))
    for env in envs:
        env.reset(seed=1)
    for call in [
        lambda e: e.step(np.array([np.nan, 0, 0.1], np.float32)),
        lambda e: e.step(np.array([0, np.inf, 0.1], np.float32)),
        lambda e: e.reset(options={"tissue": "heart"}),
        lambda e: e.reset(options={"colour": "red"}),
    ]:
        messages = []
        for env in envs:
            with pytest.raises(ValueError) as caught:
                call(env)
            messages.append(str(caught.value))
        assert messages[0] == messages[1] and "`" in messages[0], messages
    for env in envs:
        env.close()
        with pytest.raises(TissueScanError, match="closed"):
            env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="backend"):
        TissueScanEnv(backend="native", address="127.0.0.1:9")
    with pytest.raises(ValueError, match="backend"):
        TissueScanEnv(backend="carrier-pigeon")


@pytest.mark.parametrize("backend", ["native", "grpc"])
def test_check_env_passes_on_both_backends(backend):
    for task in ("contour", "raster"):
        env = TissueScanEnv(task=task, image_size=32, render_mode="rgb_array", backend=backend)
        check_env(env, skip_render_check=False)
        env.close()


def test_a_panic_inside_the_extension_is_an_exception_and_the_process_goes_on():
    config = env_config("raster", "liver", 32, True, "float32", False, 0.01, None, 0.0)
    env = NativeEnv(config, panic_on_seed=7)
    env.reset(1, "")
    with pytest.raises(TissueScanError, match="failed and was closed: injected failure"):
        env.reset(7, "")
    with pytest.raises(TissueScanError, match="closed"):
        env.reset(1, "")
    other = TissueScanEnv(image_size=32)
    other.reset(seed=7)
    other.close()


@pytest.mark.parametrize("backend", ["native", "grpc"])
def test_send_and_recv_give_what_step_gives(backend):
    kwargs = dict(num_envs=3, task="raster", tissue="all", image_size=32, max_episode_steps=5, backend=backend)
    split = tissue_scan_gym.TissueScanVectorEnv(**kwargs)
    whole = tissue_scan_gym.TissueScanVectorEnv(**kwargs)
    obs, _ = split.reset(seed=2)
    whole.reset(seed=2)
    for t in range(12):
        actions = obs["position"] - np.float32([0, 0, 0.005])
        split.send(actions)
        with pytest.raises(TissueScanError, match="in flight"):
            split.send(actions)
        step = split.recv()
        assert_same(step, whole.step(actions), f"step {t}")
        obs = step[0]
    with pytest.raises(TissueScanError, match="send"):
        split.recv()
    split.close()
    whole.close()


@pytest.mark.parametrize("context", ["fork", "forkserver"])
def test_async_vector_env_workers_run_the_native_backend(context):
    assert context in multiprocessing.get_all_start_methods()
    # The parent makes an env first (AsyncVectorEnv does too, for the spaces): a forked worker
    # must open its own devices rather than use or free the parent's.
    parent = TissueScanEnv(image_size=32)
    parent.reset(seed=0)
    envs = gym.make_vec(
        "TissueScan-v0", num_envs=2, vectorization_mode="async", vector_kwargs={"context": context}, image_size=32
    )
    obs, _ = envs.reset(seed=[4, 9])
    single = TissueScanEnv(image_size=32)
    np.testing.assert_array_equal(obs["rgb"][1], single.reset(seed=9)[0]["rgb"])
    for _ in range(3):
        obs, rewards, *_ = envs.step(obs["position"])
    assert obs["rgb"].shape == (2, 32, 32, 3) and rewards.shape == (2,)
    envs.close()
    parent.step(parent.expert_action())
    parent.close()
    single.close()
