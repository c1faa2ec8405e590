"""The native vector environment: N environments of one session, stepped together in parallel on
the server, one RPC per batched step."""
from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ._pb import env_pb2 as pb
from .env import _Connection, _env_config, _info, _reset_request_options, _space, _tensor, _unseeded


class TissueScanVectorEnv(VectorEnv):
    """``num_envs`` TissueScan environments stepped together by the server.

    Made by ``gym.make_vec("TissueScan-v0", num_envs=N, vectorization_mode="vector_entry_point",
    ...)`` with the single environment's arguments (see ``TissueScanEnv``). It returns what
    ``gymnasium.vector.SyncVectorEnv`` over N ``TissueScanEnv`` returns for the same seeds (the
    same observations, rewards, flags and infos), with autoreset in ``NEXT_STEP`` mode: the step
    after an environment's episode ended resets it, ignores its action and reports reward 0.
    Each step is one ``VectorStep`` RPC; the server steps the environments on parallel threads.
    ``render_mode`` is not supported (render one ``TissueScanEnv`` for pictures).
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
        address: str | None = None,
        token: str | None = None,
        tls_ca: str | None = None,
        server_binary: str | None = None,
        timeout: float = 60.0,
        max_episode_steps: int | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"invalid `render_mode` {render_mode!r}: the vector environment renders nothing (use None)")
        self._env_id = None
        self._connection = _Connection(address, token, tls_ca, server_binary, timeout)
        self.address = self._connection.address
        config = _env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation)
        try:
            created = self._create(config, num_envs)
            # gym.make_vec passes the registration's time limit; like gym.make's TimeLimit it may
            # only shorten episodes, never lengthen the task's own.
            if max_episode_steps is not None and max_episode_steps < created.spec.max_episode_steps:
                self._connection.call("CloseEnv", pb.CloseEnvRequest(env_id=created.env_id))
                config.max_episode_steps = max_episode_steps
                created = self._create(config, num_envs)
        except BaseException:
            self.close()
            raise
        spec = created.spec
        self.num_envs = created.num_envs
        self.spec_proto = spec
        self.single_observation_space = spaces.Dict({f.name: _space(f) for f in spec.observations})
        self.single_action_space = _space(spec.action)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = spec.max_episode_steps
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": [], "render_fps": spec.render_fps}
        self.render_mode = None
        # Per environment: its seeded generator (drawn from for unseeded resets, as the single
        # environment does) and whether it resets on the next step.
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)

    def _create(self, config: pb.EnvConfig, num_envs: int) -> pb.CreateVectorEnvResponse:
        created = self._connection.call("CreateVectorEnv", pb.CreateVectorEnvRequest(config=config, num_envs=num_envs), wait=True)
        self._env_id = created.env_id
        return created

    def _observation(self, tensors) -> dict[str, np.ndarray]:
        return {name: _tensor(tensors[name]) for name in self.single_observation_space.spaces}

    def _infos(self, infos) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for i, info in enumerate(infos):
            out = self._add_info(out, _info(info), i)
        return out

    def _draw(self, i: int) -> int:
        if self._rngs[i] is None:
            self._rngs[i], _ = seeding.np_random(None)
        return _unseeded(self._rngs[i])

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
        request = pb.VectorResetRequest(env_id=self._env_id, seeds=seeds, options=_reset_request_options(options))
        r = self._connection.call("VectorReset", request)
        self._autoreset[:] = False
        return self._observation(r.observation), self._infos(r.infos)

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, 3):
            raise ValueError(f"invalid `actions`: shape {actions.shape}, expected ({self.num_envs}, 3)")
        # Seeds only for the environments that reset on this step, drawn as their reset() would.
        reset_seeds = [self._draw(i) if self._autoreset[i] else 0 for i in range(self.num_envs)]
        tensor = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[self.num_envs, 3], data=actions.astype("<f4").tobytes())
        r = self._connection.call("VectorStep", pb.VectorStepRequest(env_id=self._env_id, actions=tensor, reset_seeds=reset_seeds))
        terminated = np.array(r.terminated, dtype=np.bool_)
        truncated = np.array(r.truncated, dtype=np.bool_)
        self._autoreset = terminated | truncated
        rewards = np.array(r.rewards, dtype=np.float64)
        return self._observation(r.observation), rewards, terminated, truncated, self._infos(r.infos)

    def close_extras(self, **kwargs):
        if getattr(self, "_connection", None) is not None:
            self._connection.close(self._env_id)
            self._connection = self._env_id = None
