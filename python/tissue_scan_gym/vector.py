"""The vector environment: N environments stepped together on parallel threads, in this process
(the native extension) or by a server (one RPC per batched step)."""
from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import backend as _backend


def _draw(rngs: list, i: int) -> int:
    """Environment i's next unseeded reset seed, from its generator (seeded by its last seeded
    reset, as the single environment's is)."""
    if rngs[i] is None:
        rngs[i], _ = seeding.np_random(None)
    return _backend.unseeded(rngs[i])


def _batch_infos(infos: list[dict[str, Any]], with_masks: bool) -> dict[str, Any]:
    """One array per key over the environments' flat infos (every one has every key), typed as
    gymnasium's ``VectorEnv._add_info`` types them (numbers by their Python type, the rest as
    objects), and with ``with_masks`` its ``_key`` masks, all set."""
    out: dict[str, Any] = {}
    for key in infos[0]:
        values = [info[key] for info in infos]
        kind = type(values[0])
        numeric = kind in (int, float, bool) or issubclass(kind, np.number)
        out[key] = np.array(values, dtype=kind if numeric else object)
        if with_masks:
            out[f"_{key}"] = np.ones(len(infos), dtype=np.bool_)
    return out


def _open_limited(open_sim, config, max_episode_steps: int | None):
    """``open_sim()`` on ``config``, again with ``max_episode_steps`` where that shortens the
    task's episodes: like gym.make's TimeLimit it may only shorten them, never lengthen them."""
    sim = open_sim()
    if max_episode_steps is not None and max_episode_steps < sim.spec.max_episode_steps:
        sim.close()
        config.max_episode_steps = max_episode_steps
        sim = open_sim()
    return sim


def _reset_seeds(seed, rngs: list) -> list[int]:
    """The seeds of a reset of every environment: ``seed`` None (each its own stream), an int
    (environment i gets seed + i) or one seed (or None) per environment, as SyncVectorEnv takes
    them; a seed given reseeds the environment's generator."""
    n = len(rngs)
    if seed is None:
        seed = [None] * n
    elif isinstance(seed, (int, np.integer)):
        seed = [int(seed) + i for i in range(n)]
    if len(seed) != n:
        raise ValueError(f"invalid `seed`: {len(seed)} seeds for num_envs={n}")
    seeds = []
    for i, s in enumerate(seed):
        if s is None:
            seeds.append(_draw(rngs, i))
        else:
            rngs[i], _ = seeding.np_random(int(s))
            seeds.append(int(s))
    return seeds


class TissueScanVectorEnv(VectorEnv):
    """``num_envs`` TissueScan environments stepped together on parallel threads.

    Made by ``gym.make_vec("TissueScan-v0", num_envs=N, vectorization_mode="vector_entry_point",
    ...)`` with the single environment's arguments (see ``TissueScanEnv``; ``backend="native"``,
    the default, steps them in this process with the GIL released; ``"grpc"`` on a server, one
    ``VectorStep`` RPC per step). It returns what ``gymnasium.vector.SyncVectorEnv`` over N
    ``TissueScanEnv`` returns for the same seeds (the same observations, rewards, flags and
    infos), with autoreset in ``NEXT_STEP`` mode: the step after an environment's episode ended
    resets it, ignores its action and reports reward 0. ``send(actions)`` starts a step and
    returns at once, ``recv()`` waits for its result (EnvPool's asynchronous API), so a learner
    can work while the environments step; ``step`` is the two together. ``render_mode`` is not
    supported (render one ``TissueScanEnv`` for pictures).
    """

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "contour",
        tissue: str = "liver",
        image_size: int = 240,
        depth: bool = True,
        depth_dtype: str = "float32",
        dynamic: bool = False,
        max_step: float = 0.01,
        seed: int | None = None,
        augmentation: float = 0.0,
        render_mode: str | None = None,
        backend: str | None = None,
        address: str | None = None,
        token: str | None = None,
        tls_ca: str | None = None,
        server_binary: str | None = None,
        timeout: float = 60.0,
        max_episode_steps: int | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"invalid `render_mode` {render_mode!r}: the vector environment renders nothing (use None)")
        self.backend = _backend.check_backend(backend, address)
        self._sim = None
        config = _backend.env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation)
        # gym.make_vec passes the registration's time limit.
        self._sim = _open_limited(
            lambda: self._open(config, num_envs, address, token, tls_ca, server_binary, timeout), config, max_episode_steps
        )
        self.address = getattr(getattr(self._sim, "connection", None), "address", None)
        spec = self.spec_proto = self._sim.spec
        self.num_envs = num_envs
        self.single_observation_space = spaces.Dict({f.name: _backend.space(f) for f in spec.observations})
        self.single_action_space = _backend.space(spec.action)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = spec.max_episode_steps
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": [], "render_fps": spec.render_fps}
        self.render_mode = None
        # Per environment: its seeded generator (drawn from for unseeded resets, as the single
        # environment does) and whether it resets on the next step.
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)
        self._in_flight = False

    def _open(self, config, num_envs, address, token, tls_ca, server_binary, timeout):
        if self.backend == "native":
            return _backend.NativeVectorEnv(config, num_envs)
        connection = _backend._Connection(address, token, tls_ca, server_binary, timeout)
        return _backend.GrpcVectorEnv(config, num_envs, connection)

    def _live(self):
        if self._sim is None:
            raise _backend.TissueScanError("the vector environment is closed")
        return self._sim

    def _observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {name: observation[name] for name in self.single_observation_space.spaces}

    def _infos(self, infos) -> dict[str, Any]:
        # What gymnasium's _add_info makes of every environment's flat info, built per key.
        return _batch_infos([_backend.info_dict(i) for i in infos], with_masks=True)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Resets every environment: ``seed`` None (each its own stream), an int (environment i
        gets seed + i) or one seed (or None) per environment, as SyncVectorEnv takes them."""
        if options and "reset_mask" in options:
            raise ValueError("invalid `options`: reset_mask is not supported (autoreset is NEXT_STEP)")
        seeds = _reset_seeds(seed, self._rngs)
        if self._in_flight:
            raise _backend.TissueScanError("a step is in flight: call recv() first")
        observation, infos = self._live().reset(seeds, _backend.reset_tissue(options))
        self._autoreset[:] = False
        return self._observation(observation), self._infos(infos)

    def send(self, actions) -> None:
        """Starts a step of every environment towards ``actions`` and returns at once."""
        if self._in_flight:
            raise _backend.TissueScanError("a step is already in flight: call recv() first")
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, 3):
            raise ValueError(f"invalid `actions`: shape {actions.shape}, expected ({self.num_envs}, 3)")
        # Seeds only for the environments that reset on this step, drawn as their reset() would.
        reset_seeds = [_draw(self._rngs, i) if self._autoreset[i] else 0 for i in range(self.num_envs)]
        self._live().send(actions, reset_seeds)
        self._in_flight = True

    def recv(self):
        """Waits for the step ``send`` started: what ``step`` returns."""
        if not self._in_flight:
            raise _backend.TissueScanError("no step in flight: call send() first")
        self._in_flight = False
        observation, rewards, terminated, truncated, infos = self._live().recv()
        self._autoreset = terminated | truncated
        return self._observation(observation), rewards, terminated, truncated, self._infos(infos)

    def step(self, actions):
        self.send(actions)
        return self.recv()

    def close_extras(self, **kwargs):
        if getattr(self, "_sim", None) is not None:
            self._sim.close()
            self._sim = None


class TissueScanEnvPool:
    """EnvPool's asynchronous execution over ``num_envs`` environments in this process, each on a
    thread of its own.

    ``async_reset()`` starts every reset; ``recv()`` waits for the first ``batch_size``
    environments to finish and returns their observations, rewards, terminated and truncated
    flags and infos, in the order they finished, with their ids in ``info["env_id"]``;
    ``send(actions, env_id)`` starts those environments' next steps and returns at once. With
    ``batch_size < num_envs`` the learner acts on whichever environments finished first instead
    of waiting for the slowest, so every environment keeps stepping. Each environment resets
    itself on the step after its episode ended (``NEXT_STEP``, as ``TissueScanVectorEnv``), and
    its episodes are those one ``TissueScanEnv`` gives for the same seeds and actions, whatever
    the order they finish in. ``reset()`` and, with ``batch_size == num_envs``, ``step(actions)``
    return every environment in id order, as ``TissueScanVectorEnv`` does. Arguments as
    ``TissueScanEnv``'s (``max_episode_steps`` may shorten episodes); the native backend only.
    """

    def __init__(
        self,
        num_envs: int = 1,
        batch_size: int | None = None,
        task: str = "contour",
        tissue: str = "liver",
        image_size: int = 240,
        depth: bool = True,
        depth_dtype: str = "float32",
        dynamic: bool = False,
        max_step: float = 0.01,
        seed: int | None = None,
        augmentation: float = 0.0,
        max_episode_steps: int | None = None,
    ):
        batch_size = num_envs if batch_size is None else batch_size
        if not 1 <= batch_size <= num_envs:
            raise ValueError(f"invalid `batch_size` {batch_size}: 1 to num_envs ({num_envs})")
        self._sim = None
        config = _backend.env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation)
        self._sim = _open_limited(lambda: _backend.NativeEnvPool(config, num_envs), config, max_episode_steps)
        spec = self.spec_proto = self._sim.spec
        self.num_envs, self.batch_size = num_envs, batch_size
        self.single_observation_space = spaces.Dict({f.name: _backend.space(f) for f in spec.observations})
        self.single_action_space = _backend.space(spec.action)
        self.observation_space = batch_space(self.single_observation_space, batch_size)
        self.action_space = batch_space(self.single_action_space, batch_size)
        self.max_episode_steps = spec.max_episode_steps
        self._rngs: list[np.random.Generator | None] = [None] * num_envs
        self._autoreset = np.zeros(num_envs, dtype=np.bool_)

    def _live(self):
        if self._sim is None:
            raise _backend.TissueScanError("the environment pool is closed")
        return self._sim

    def async_reset(self, seed: int | list[int | None] | None = None, options: dict | None = None) -> None:
        """Starts a reset of every environment (``seed`` as ``TissueScanVectorEnv.reset`` takes
        it); ``recv`` returns them."""
        self._live().reset(_reset_seeds(seed, self._rngs), _backend.reset_tissue(options))
        self._autoreset[:] = False

    def recv(self, batch_size: int | None = None):
        """Waits for the first ``batch_size`` (by default the pool's) environments to finish."""
        observation, rewards, terminated, truncated, infos, env_id = self._live().recv(batch_size or self.batch_size)
        self._autoreset[env_id] = terminated | truncated
        info = _batch_infos([_backend.info_dict(i) for i in infos], with_masks=False)
        info["env_id"] = env_id
        observation = {name: observation[name] for name in self.single_observation_space.spaces}
        return observation, rewards, terminated, truncated, info

    def send(self, actions, env_id=None) -> None:
        """Starts a step of each environment ``env_id[j]`` (all, in order, by default) towards
        ``actions[j]`` and returns at once."""
        env_id = np.arange(self.num_envs) if env_id is None else np.asarray(env_id, dtype=np.int64).reshape(-1)
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        if actions.shape != (len(env_id), 3):
            raise ValueError(f"invalid `actions`: shape {actions.shape}, expected ({len(env_id)}, 3), one per env_id")
        if len(env_id) and not (0 <= env_id.min() and env_id.max() < self.num_envs):
            raise ValueError(f"invalid `env_id`: {env_id.tolist()}, expected ids 0 to {self.num_envs - 1}")
        # Autoreset seeds are drawn as their reset() would; a refused send gives its draws back.
        rngs = self._rngs
        drawn = {int(i): rngs[i] and rngs[i].bit_generator.state for i in env_id if self._autoreset[i]}
        reset_seeds = [_draw(rngs, int(i)) if self._autoreset[i] else 0 for i in env_id]
        try:
            self._live().send(actions, env_id.tolist(), reset_seeds)
        except BaseException:
            for i, state in drawn.items():
                if state is None:
                    rngs[i] = None
                else:
                    rngs[i].bit_generator.state = state
            raise

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Resets every environment and waits: observations and infos in id order."""
        self.async_reset(seed, options)
        observation, _, _, _, info = self._in_id_order(self.recv(self.num_envs))
        return observation, info

    def step(self, actions):
        """With ``batch_size == num_envs``: steps every environment and waits, results in id order."""
        if self.batch_size != self.num_envs:
            raise _backend.TissueScanError(
                f"step() needs batch_size == num_envs ({self.num_envs}); with batch_size {self.batch_size} "
                "use send(actions, env_id) and recv()"
            )
        self.send(actions)
        return self._in_id_order(self.recv())

    @staticmethod
    def _in_id_order(result):
        observation, rewards, terminated, truncated, info = result
        order = np.argsort(info["env_id"])
        pick = lambda x: x[order]  # noqa: E731
        info = {key: pick(value) for key, value in info.items()}
        return {k: pick(v) for k, v in observation.items()}, pick(rewards), pick(terminated), pick(truncated), info

    def close(self) -> None:
        if getattr(self, "_sim", None) is not None:
            self._sim.close()
            self._sim = None

    def __del__(self):
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
