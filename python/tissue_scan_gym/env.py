"""The gymnasium environment ``TissueScan-v0``: the simulator in this process (the native
extension) or behind a TissueScan gRPC server."""
from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from . import backend as _backend
from .backend import TissueScanConnectionError, TissueScanError, _find_server_binary

__all__ = ["TissueScanEnv", "TissueScanError", "TissueScanConnectionError", "_find_server_binary"]


class TissueScanEnv(gymnasium.Env):
    """Robot-assisted tissue surface scanning (MACT), simulated in this process or by a
    ``tissue-scan serve`` server.

    ## Description
    A 5 mm probe with fixed vertical orientation and a wrist RGB-D camera moves over a soft-tissue
    surface. At each reset a random irregular target region is drawn in the wrist image and
    projected onto the tissue (shown green). The task is to trace its boundary (``task="contour"``)
    or sweep all of it (``task="raster"``) while staying on the surface.

    ## Action Space
    ``Box(low, high, (3,), float32)``: the next probe tip position in metres (world frame, z up),
    bounded by the workspace box. The server limits each move to ``max_step`` metres and to the
    box, and reports it in ``info["clamped"]``.

    ## Observation Space
    ``Dict(rgb=Box(0, 255, (H, W, 3), uint8), depth=Box(0, 0.3, (H, W, 1), float32),
    position=Box(low, high, (3,), float32))``: the wrist camera image, its depth along the
    optical axis in metres (0 where invalid, valid 7-30 cm like a RealSense D405), and the tip
    position. ``depth`` is absent with ``depth=False``; with ``depth_dtype="uint16"`` it is
    ``Box(0, 300, (H, W, 1), uint16)`` in millimetres (rounded; half the bytes on the wire).
    Spaces are built from the server's spec.

    ## Rewards
    The score of the paper's eq. 1: coverage (percent of target points within 5 mm of a visited
    tip position) minus 0.5 x the mean tip-to-surface distance in mm. The reward of a step is the
    change of the score, so an episode's return is its final score. ``info`` carries
    ``coverage``, ``penalty``, ``score``, ``e_mm``, ``mean_e_mm``, ``covered_points``,
    ``total_points``, ``is_success`` and the reward terms ``reward_coverage`` and
    ``reward_penalty``.

    ## Starting State
    A tissue (one model, or one of five with ``tissue="all"``), the tip 2-5 cm above it at a
    random position, and a fresh target region, all drawn from the reset seed.

    ## Episode End
    Truncation after the task's episode length (100 steps contour, 150 raster); there is no
    terminal state (``terminated`` is always False), as in the paper's fixed-length episodes.

    ## Arguments
    ``task`` ("contour" | "raster"), ``tissue`` (liver, kidney, stomach, colon, lung, or "all"),
    ``image_size`` (wrist image side, default 240), ``depth`` (default True), ``depth_dtype``
    ("float32" metres, default, or "uint16" millimetres), ``dynamic`` (shift
    the tissue once per episode), ``max_step`` (metres, default 0.01), ``seed`` (first seed of
    unseeded resets), ``augmentation`` (0-1, training image augmentations), ``render_mode``
    ("rgb_array": overview camera; "depth_array", "rgbd_tuple": wrist camera), ``backend``
    ("native": the simulator in this process, the default; "grpc": a server, the default when
    ``address`` is given), ``address`` ("host:port" or "unix:PATH" of a running server; with
    backend="grpc" and no address, the process's embedded server, one that every gRPC env of the
    process shares), ``token``, ``tls_ca`` (PEM file: connect with TLS), ``server_binary`` (path
    to ``tissue-scan``), ``timeout`` (seconds per request). Both backends give the same spaces,
    observations, rewards, infos and errors.

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 4}

    def __init__(
        self,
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
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"invalid `render_mode` {render_mode!r}: expected one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.backend = _backend.check_backend(backend, address)
        self._sim = None
        config = _backend.env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation)
        if self.backend == "native":
            self._sim = _backend.NativeEnv(config)
            self.address = None
        else:
            connection = _backend._Connection(address, token, tls_ca, server_binary, timeout)
            self.address = connection.address
            self._sim = _backend.GrpcEnv(config, connection)
        spec = self.spec_proto = self._sim.spec
        self.observation_space = spaces.Dict({f.name: _backend.space(f) for f in spec.observations})
        self.action_space = _backend.space(spec.action)
        self.max_episode_steps = spec.max_episode_steps
        self.metadata = dict(self.metadata, render_fps=spec.render_fps)
        self._last_obs = None

    def _observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._last_obs = observation
        return {name: observation[name] for name in self.observation_space.spaces}

    def _open(self):
        if self._sim is None:
            raise TissueScanError("the environment is closed")
        return self._sim

    # -- gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        tissue = _backend.reset_tissue(options)
        if seed is None:
            seed = _backend.unseeded(self.np_random)
        observation, info = self._open().reset(seed, tissue)
        return self._observation(observation), _backend.info_dict(info)

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (3,):
            raise ValueError(f"invalid `action`: shape {action.shape}, expected (3,)")
        observation, reward, terminated, truncated, info = self._open().step(np.ascontiguousarray(action))
        return self._observation(observation), reward, terminated, truncated, _backend.info_dict(info)

    def expert_action(self, steps: int | None = None) -> np.ndarray:
        """The scripted expert's answer at the current state (the simulator's geometry), whoever
        drove the probe there: its next action, shape (3,), or with `steps` its next `steps`
        targets if it took over now, shape (steps, 3) (a chunk label for DAgger-style
        imitation). Changes nothing: stepping with exactly the action moves the expert along
        its plan, any other step is tracked as visited path."""
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= 1000):
            raise ValueError(f"invalid `steps`: {steps!r}, expected an integer from 1 to 1000")
        targets = self._open().expert(int(steps or 1))
        return targets[0] if steps is None else targets

    def render(self):
        if self.render_mode == "rgb_array":
            return self._open().render()
        if self._last_obs is None:
            return None
        # Gymnasium's depth frames are (H, W).
        depth = self._last_obs.get("depth")
        depth = None if depth is None else depth[..., 0]
        if self.render_mode == "depth_array":
            return depth
        if self.render_mode == "rgbd_tuple":
            return self._last_obs["rgb"], depth
        return None

    def close(self):
        if getattr(self, "_sim", None) is not None:
            self._sim.close()
            self._sim = None
        super().close()
