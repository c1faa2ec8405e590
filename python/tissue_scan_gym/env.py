"""The gymnasium environment, a thin client of the TissueScan gRPC service."""
from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import subprocess
import tempfile
import weakref
from typing import Any

import grpc
import gymnasium
import numpy as np
from gymnasium import spaces

from ._pb import env_pb2 as pb
from ._pb import env_pb2_grpc as pb_grpc

_DTYPES = {
    pb.DTYPE_UINT8: np.dtype(np.uint8),
    pb.DTYPE_UINT16: np.dtype("<u2"),
    pb.DTYPE_FLOAT32: np.dtype("<f4"),
    pb.DTYPE_FLOAT64: np.dtype("<f8"),
}
_MAX_MESSAGE = 16 << 20


class TissueScanError(RuntimeError):
    """A failure of the TissueScan server (other than bad input, which raises ValueError)."""


class TissueScanConnectionError(TissueScanError):
    """The server could not be reached, or went away."""


def _find_server_binary() -> str:
    """`$TISSUE_SCAN_BIN`, `tissue-scan` on PATH, or the workspace's build."""
    candidates = [os.environ.get("TISSUE_SCAN_BIN"), shutil.which("tissue-scan")]
    repo = pathlib.Path(__file__).resolve().parents[2]
    # CARGO_TARGET_DIR, the setup script's shared build directory, then the plain workspace one.
    for target in [os.environ.get("CARGO_TARGET_DIR"), pathlib.Path.home() / ".cache/tissuescan/target", repo / "target"]:
        if target:
            candidates += [str(pathlib.Path(target) / profile / "tissue-scan") for profile in ("release", "debug")]
    for c in candidates:
        if c and os.access(c, os.X_OK):
            return c
    raise TissueScanConnectionError(
        "no tissue-scan binary: set TISSUE_SCAN_BIN, put tissue-scan on PATH, or build the workspace (cargo build)"
    )


class _EmbeddedServer:
    """A private `tissue-scan serve` on a Unix domain socket in a fresh private directory (no TCP
    stack between this process and the server; no port to pick), stopped on close and at exit."""

    def __init__(self, binary: str | None):
        binary = binary or _find_server_binary()
        self.directory = tempfile.mkdtemp(prefix="tissue-scan-")
        socket = os.path.join(self.directory, "grpc.sock")
        self.process = subprocess.Popen(
            [binary, "serve", "--addr", f"unix:{socket}", "--log-level", "warn"],
            stdout=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        line = self.process.stdout.readline().strip()
        if not line.startswith("listening on "):
            self.stop()
            raise TissueScanConnectionError(f"{binary} serve did not start (said {line!r})")
        self.address = line.removeprefix("listening on ")
        self._finalizer = weakref.finalize(self, _stop_process, self.process, self.directory)
        atexit.register(self._finalizer)

    def stop(self) -> None:
        _stop_process(self.process, self.directory)


def _stop_process(process: subprocess.Popen, directory: str) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    shutil.rmtree(directory, ignore_errors=True)


class _Connection:
    """A channel to a server (a private embedded one unless `address` is given), with the error
    mapping every call goes through: bad input raises ValueError, a lost server
    TissueScanConnectionError, anything else TissueScanError."""

    def __init__(self, address: str | None, token: str | None, tls_ca: str | None, server_binary: str | None, timeout: float):
        self.server = None if address else _EmbeddedServer(server_binary)
        self.address = address or self.server.address
        self.timeout = timeout
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        options = [("grpc.max_receive_message_length", _MAX_MESSAGE), ("grpc.max_send_message_length", 1 << 20)]
        if self.address.startswith("unix:"):
            # grpc's default authority for a socket is the escaped path, which the server's HTTP/2
            # stack refuses as malformed (RST_STREAM PROTOCOL_ERROR).
            options.append(("grpc.default_authority", "localhost"))
        if tls_ca:
            credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(tls_ca).read_bytes())
            self.channel = grpc.secure_channel(self.address, credentials, options=options)
        else:
            self.channel = grpc.insecure_channel(self.address, options=options)
        self.stub = pb_grpc.TissueScanStub(self.channel)

    def call(self, method: str, request, wait: bool = False):
        try:
            return getattr(self.stub, method)(request, timeout=self.timeout, metadata=self.metadata, wait_for_ready=wait)
        except grpc.RpcError as e:
            code, details = e.code(), e.details()
            if code == grpc.StatusCode.INVALID_ARGUMENT:
                raise ValueError(details) from None
            if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                raise TissueScanConnectionError(f"TissueScan server at {self.address}: {details}") from None
            raise TissueScanError(f"TissueScan server at {self.address}: {code.name}: {details}") from None

    def close(self, env_id: str | None) -> None:
        """Closes `env_id` (if any) best-effort, then the channel and the embedded server."""
        if env_id is not None:
            try:
                self.stub.CloseEnv(pb.CloseEnvRequest(env_id=env_id), timeout=5, metadata=self.metadata)
            except grpc.RpcError:
                pass
        self.channel.close()
        if self.server is not None:
            self.server.stop()
            self.server = None


def _env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation) -> pb.EnvConfig:
    config = pb.EnvConfig(
        task=task,
        tissue=tissue,
        image_size=image_size,
        depth=depth,
        depth_dtype=depth_dtype,
        dynamic=dynamic,
        max_step=max_step,
        augmentation=pb.Augmentation(strength=augmentation),
    )
    if seed is not None:
        config.seed = seed
    return config


def _reset_request_options(options: dict | None) -> pb.ResetOptions:
    options = options or {}
    unknown = set(options) - {"tissue"}
    if unknown:
        raise ValueError(f"invalid `options`: unknown keys {sorted(unknown)} (supported: tissue)")
    return pb.ResetOptions(tissue=options.get("tissue", ""))


def _info(info: pb.Info) -> dict[str, Any]:
    return {f.name: getattr(info, f.name) for f in pb.Info.DESCRIPTOR.fields}


def _unseeded(rng: np.random.Generator) -> int:
    """The seed of an unseeded reset, drawn from the env's seeded generator so that
    reset(seed=s) followed by reset() repeats exactly (gymnasium's contract)."""
    return int(rng.integers(0, 2**63 - 1))


def _tensor(t: pb.Tensor) -> np.ndarray:
    return np.frombuffer(t.data, dtype=_DTYPES[t.dtype]).reshape(tuple(t.shape)).copy()


def _space(field: pb.TensorSpec) -> spaces.Box:
    dtype = _DTYPES[field.dtype]
    shape = tuple(field.shape)
    low = np.array(field.low if len(field.low) > 1 else list(field.low) * int(np.prod(shape)), dtype=np.float64).reshape(shape)
    high = np.array(field.high if len(field.high) > 1 else list(field.high) * int(np.prod(shape)), dtype=np.float64).reshape(shape)
    return spaces.Box(low=low.astype(dtype), high=high.astype(dtype), shape=shape, dtype=dtype)


class TissueScanEnv(gymnasium.Env):
    """Robot-assisted tissue surface scanning (MACT), served by ``tissue-scan serve``.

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
    ("rgb_array": overview camera; "depth_array", "rgbd_tuple": wrist camera), ``address``
    ("host:port" of a running server; default: start a private one), ``token``, ``tls_ca``
    (PEM file: connect with TLS), ``server_binary`` (path to ``tissue-scan``), ``timeout``
    (seconds per request).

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
        address: str | None = None,
        token: str | None = None,
        tls_ca: str | None = None,
        server_binary: str | None = None,
        timeout: float = 60.0,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"invalid `render_mode` {render_mode!r}: expected one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self._env_id = None
        self._connection = _Connection(address, token, tls_ca, server_binary, timeout)
        self.address = self._connection.address
        config = _env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation)
        try:
            spec = self._call("CreateEnv", pb.CreateEnvRequest(config=config), wait=True).spec
        except BaseException:
            self.close()
            raise
        self._env_id = spec.env_id
        self.spec_proto = spec
        self.observation_space = spaces.Dict({f.name: _space(f) for f in spec.observations})
        self.action_space = _space(spec.action)
        self.max_episode_steps = spec.max_episode_steps
        self.metadata = dict(self.metadata, render_fps=spec.render_fps)
        self._last_obs = None

    # -- plumbing -------------------------------------------------------------------------------

    def _call(self, method: str, request, wait: bool = False):
        return self._connection.call(method, request, wait)

    def _observation(self, tensors) -> dict[str, np.ndarray]:
        obs = {name: _tensor(t) for name, t in tensors.items()}
        self._last_obs = obs
        return {name: obs[name] for name in self.observation_space.spaces}

    # -- gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        request_options = _reset_request_options(options)
        if seed is None:
            seed = _unseeded(self.np_random)
        request = pb.ResetRequest(env_id=self._env_id, seed=seed, options=request_options)
        response = self._call("Reset", request)
        return self._observation(response.observation), _info(response.info)

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (3,):
            raise ValueError(f"invalid `action`: shape {action.shape}, expected (3,)")
        tensor = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[3], data=action.astype("<f4").tobytes())
        r = self._call("Step", pb.StepRequest(env_id=self._env_id, action=tensor))
        return self._observation(r.observation), r.reward, r.terminated, r.truncated, _info(r.info)

    def expert_action(self, steps: int | None = None) -> np.ndarray:
        """The scripted expert's answer at the current state (the server's geometry), whoever
        drove the probe there: its next action, shape (3,), or with `steps` its next `steps`
        targets if it took over now, shape (steps, 3) (a chunk label for DAgger-style
        imitation). Changes nothing: stepping with exactly the action moves the expert along
        its plan, any other step is tracked as visited path."""
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= 1000):
            raise ValueError(f"invalid `steps`: {steps!r}, expected an integer from 1 to 1000")
        request = pb.ExpertActionRequest(env_id=self._env_id, steps=steps or 0)
        return _tensor(self._call("ExpertAction", request).action)

    def render(self):
        if self.render_mode == "rgb_array":
            return _tensor(self._call("Render", pb.RenderRequest(env_id=self._env_id)).image)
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
        if getattr(self, "_connection", None) is not None:
            self._connection.close(self._env_id)
            self._connection = self._env_id = None
        super().close()
