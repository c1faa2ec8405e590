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
        self._sim = self._open(config, num_envs, address, token, tls_ca, server_binary, timeout)
        # gym.make_vec passes the registration's time limit; like gym.make's TimeLimit it may
        # only shorten episodes, never lengthen the task's own.
        if max_episode_steps is not None and max_episode_steps < self._sim.spec.max_episode_steps:
            self._sim.close()
            config.max_episode_steps = max_episode_steps
            self._sim = self._open(config, num_envs, address, token, tls_ca, server_binary, timeout)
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
        out: dict[str, Any] = {}
        for i, info in enumerate(infos):
            out = self._add_info(out, _backend.info_dict(info), i)
        return out

    def _draw(self, i: int) -> int:
        if self._rngs[i] is None:
            self._rngs[i], _ = seeding.np_random(None)
        return _backend.unseeded(self._rngs[i])

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Resets every environment: ``seed`` None (each its own stream), an int (environment i
        gets seed + i) or one seed (or None) per environment, as SyncVectorEnv takes them."""
        if options and "reset_mask" in options:
            raise ValueError("invalid `options`: reset_mask is not supported (autoreset is NEXT_STEP)")
        if seed is None:
            seed = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seed = [int(seed) + i for i in range(self.num_envs)]
        if len(seed) != self.num_envs:
            raise ValueError(f"invalid `seed`: {len(seed)} seeds for num_envs={self.num_envs}")
        seeds = []
        for i, s in enumerate(seed):
            if s is None:
                seeds.append(self._draw(i))
            else:
                self._rngs[i], _ = seeding.np_random(int(s))
                seeds.append(int(s))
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
        reset_seeds = [self._draw(i) if self._autoreset[i] else 0 for i in range(self.num_envs)]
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
