"""How an environment reaches the simulator: in this process through the native extension
(``tissue_scan_gym._native``, the default), or over gRPC (a server at ``address``, or one embedded
server per Python process that every gRPC environment of the process shares).

Both backends take the same ``EnvConfig`` message, return the same ``EnvSpec`` and ``Info``
messages (the extension encodes them with the server's own conversion), observations as numpy
arrays and the same errors: bad input raises ``ValueError`` naming the field, anything else
``TissueScanError``.
"""
from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import subprocess
import tempfile
import threading
from typing import Any

import grpc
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
_PACKAGE = pathlib.Path(__file__).resolve().parent
BACKENDS = ("native", "grpc")


class TissueScanError(RuntimeError):
    """A failure of the simulator (other than bad input, which raises ValueError)."""


class TissueScanConnectionError(TissueScanError):
    """The server could not be reached, or went away."""


def packaged_assets() -> str | None:
    """The tissue models a wheel ships (``tissue_scan_gym/assets/tissues``), if it does."""
    assets = _PACKAGE / "assets" / "tissues"
    return str(assets) if assets.is_dir() else None


def _find_server_binary() -> str:
    """`$TISSUE_SCAN_BIN`, the binary a wheel ships, `tissue-scan` on PATH, or the workspace's build."""
    candidates = [os.environ.get("TISSUE_SCAN_BIN"), str(_PACKAGE / "bin" / "tissue-scan"), shutil.which("tissue-scan")]
    repo = _PACKAGE.parents[1]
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

    def __init__(self, binary: str):
        self.directory = tempfile.mkdtemp(prefix="tissue-scan-")
        socket = os.path.join(self.directory, "grpc.sock")
        env = dict(os.environ)
        if packaged_assets() and "TISSUE_SCAN_ASSETS" not in env:
            env["TISSUE_SCAN_ASSETS"] = packaged_assets()
        self.process = subprocess.Popen(
            [binary, "serve", "--addr", f"unix:{socket}", "--log-level", "warn"],
            stdout=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        line = self.process.stdout.readline().strip()
        if not line.startswith("listening on "):
            self.stop()
            raise TissueScanConnectionError(f"{binary} serve did not start (said {line!r})")
        self.address = line.removeprefix("listening on ")
        atexit.register(self.stop)

    def stop(self) -> None:
        process = self.process
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        shutil.rmtree(self.directory, ignore_errors=True)


# The embedded server of this process (per binary), and how many connections use it: every gRPC
# environment of one process shares one server, stopped when the last one closes. A forked child
# starts its own (the key holds the pid).
_SERVERS: dict[tuple[int, str], list] = {}
_SERVERS_LOCK = threading.Lock()


def _acquire_server(binary: str | None) -> _EmbeddedServer:
    key = (os.getpid(), binary or _find_server_binary())
    with _SERVERS_LOCK:
        entry = _SERVERS.get(key)
        if entry is None or entry[0].process.poll() is not None:
            entry = _SERVERS[key] = [_EmbeddedServer(key[1]), 0]
        entry[1] += 1
        return entry[0]


def _release_server(server: _EmbeddedServer) -> None:
    with _SERVERS_LOCK:
        for key, entry in list(_SERVERS.items()):
            if entry[0] is server:
                entry[1] -= 1
                if entry[1] > 0:
                    return
                del _SERVERS[key]
    server.stop()


class _Connection:
    """A channel to a server (the process's embedded one unless `address` is given), with the
    error mapping every call goes through: bad input raises ValueError, a lost server
    TissueScanConnectionError, anything else TissueScanError."""

    def __init__(self, address: str | None, token: str | None, tls_ca: str | None, server_binary: str | None, timeout: float):
        self.server = None if address else _acquire_server(server_binary)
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
        return self._answer(lambda: getattr(self.stub, method)(request, timeout=self.timeout, metadata=self.metadata, wait_for_ready=wait))

    def start(self, method: str, request):
        """The call in flight (a future): `finish` waits for its answer."""
        return getattr(self.stub, method).future(request, timeout=self.timeout, metadata=self.metadata)

    def finish(self, future):
        return self._answer(future.result)

    def _answer(self, call):
        try:
            return call()
        except grpc.RpcError as e:
            code, details = e.code(), e.details()
            if code == grpc.StatusCode.INVALID_ARGUMENT:
                raise ValueError(details) from None
            if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                raise TissueScanConnectionError(f"TissueScan server at {self.address}: {details}") from None
            raise TissueScanError(f"TissueScan server at {self.address}: {code.name}: {details}") from None

    def close(self, env_id: str | None) -> None:
        """Closes `env_id` (if any) best-effort, then the channel, and lets go of the embedded server."""
        if env_id is not None:
            try:
                self.stub.CloseEnv(pb.CloseEnvRequest(env_id=env_id), timeout=5, metadata=self.metadata)
            except grpc.RpcError:
                pass
        self.channel.close()
        if self.server is not None:
            _release_server(self.server)
            self.server = None


def env_config(task, tissue, image_size, depth, depth_dtype, dynamic, max_step, seed, augmentation) -> pb.EnvConfig:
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


def reset_tissue(options: dict | None) -> str:
    """The tissue override of gymnasium reset options ("" = none)."""
    options = options or {}
    unknown = set(options) - {"tissue"}
    if unknown:
        raise ValueError(f"invalid `options`: unknown keys {sorted(unknown)} (supported: tissue)")
    return options.get("tissue", "")


def info_dict(info: pb.Info) -> dict[str, Any]:
    return {f.name: getattr(info, f.name) for f in pb.Info.DESCRIPTOR.fields}


def unseeded(rng: np.random.Generator) -> int:
    """The seed of an unseeded reset, drawn from the env's seeded generator so that
    reset(seed=s) followed by reset() repeats exactly (gymnasium's contract)."""
    return int(rng.integers(0, 2**63 - 1))


def _tensor(t: pb.Tensor) -> np.ndarray:
    return np.frombuffer(t.data, dtype=_DTYPES[t.dtype]).reshape(tuple(t.shape)).copy()


def _tensors(tensors) -> dict[str, np.ndarray]:
    return {name: _tensor(t) for name, t in tensors.items()}


def space(field: pb.TensorSpec) -> spaces.Box:
    dtype = _DTYPES[field.dtype]
    shape = tuple(field.shape)
    low = np.array(field.low if len(field.low) > 1 else list(field.low) * int(np.prod(shape)), dtype=np.float64).reshape(shape)
    high = np.array(field.high if len(field.high) > 1 else list(field.high) * int(np.prod(shape)), dtype=np.float64).reshape(shape)
    return spaces.Box(low=low.astype(dtype), high=high.astype(dtype), shape=shape, dtype=dtype)


def _native():
    try:
        from . import _native as module
    except ImportError as e:
        raise TissueScanError(
            f"the in-process backend (tissue_scan_gym._native) is not built ({e}): install the package's wheel "
            "(README, 'Python package'), or use a server with address=... or backend='grpc'"
        ) from None
    return module


def check_backend(backend: str | None, address: str | None) -> str:
    """The backend to use: native unless an address (or backend='grpc') asks for a server."""
    if backend is None:
        return "grpc" if address else "native"
    if backend not in BACKENDS:
        raise ValueError(f"invalid `backend` {backend!r}: expected one of {list(BACKENDS)}")
    if backend == "native" and address:
        raise ValueError("invalid `backend` 'native' with an `address`: a server is reached with backend='grpc'")
    return backend


# -- one environment ------------------------------------------------------------------------------
# spec (pb.EnvSpec); reset(seed, tissue) -> (observation, pb.Info); step(action float32 (3,)) ->
# (observation, reward, terminated, truncated, pb.Info); expert(steps) -> float32 (steps, 3);
# render() -> uint8 (H, W, 3); close().


class NativeEnv:
    def __init__(self, config: pb.EnvConfig, panic_on_seed: int | None = None):
        self.env = _native().Env(config.SerializeToString(), packaged_assets(), panic_on_seed)
        self.spec = pb.EnvSpec.FromString(self.env.spec())

    def reset(self, seed: int, tissue: str):
        observation, info = self.env.reset(seed, tissue)
        return observation, pb.Info.FromString(info)

    def step(self, action: np.ndarray):
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, pb.Info.FromString(info)

    def expert(self, steps: int) -> np.ndarray:
        return self.env.expert_targets(steps)

    def render(self) -> np.ndarray:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


class GrpcEnv:
    def __init__(self, config: pb.EnvConfig, connection: _Connection):
        self.connection = connection
        self.env_id = None
        try:
            self.spec = connection.call("CreateEnv", pb.CreateEnvRequest(config=config), wait=True).spec
        except BaseException:
            self.close()
            raise
        self.env_id = self.spec.env_id

    def reset(self, seed: int, tissue: str):
        request = pb.ResetRequest(env_id=self.env_id, seed=seed, options=pb.ResetOptions(tissue=tissue))
        r = self.connection.call("Reset", request)
        return _tensors(r.observation), r.info

    def step(self, action: np.ndarray):
        tensor = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[3], data=action.astype("<f4").tobytes())
        r = self.connection.call("Step", pb.StepRequest(env_id=self.env_id, action=tensor))
        return _tensors(r.observation), r.reward, r.terminated, r.truncated, r.info

    def expert(self, steps: int) -> np.ndarray:
        r = self.connection.call("ExpertAction", pb.ExpertActionRequest(env_id=self.env_id, steps=steps))
        return _tensor(r.action)

    def render(self) -> np.ndarray:
        return _tensor(self.connection.call("Render", pb.RenderRequest(env_id=self.env_id)).image)

    def close(self) -> None:
        self.connection.close(self.env_id)
        self.env_id = None


# -- a vector of environments ---------------------------------------------------------------------
# spec; reset(seeds, tissue) -> (batched observation, [pb.Info]); send(actions float32 (n, 3),
# reset_seeds) starts a step; recv() -> (batched observation, rewards, terminated, truncated,
# [pb.Info]); close().


class NativeVectorEnv:
    def __init__(self, config: pb.EnvConfig, num_envs: int):
        self.envs = _native().VectorEnv(config.SerializeToString(), num_envs, packaged_assets())
        self.spec = pb.EnvSpec.FromString(self.envs.spec())

    def reset(self, seeds: list[int], tissue: str):
        observation, infos = self.envs.reset(seeds, tissue)
        return observation, [pb.Info.FromString(i) for i in infos]

    def send(self, actions: np.ndarray, reset_seeds: list[int]) -> None:
        self.envs.send(actions, reset_seeds)

    def recv(self):
        observation, rewards, terminated, truncated, infos = self.envs.recv()
        return observation, rewards, terminated, truncated, [pb.Info.FromString(i) for i in infos]

    def close(self) -> None:
        self.envs.close()


class NativeEnvPool:
    def __init__(self, config: pb.EnvConfig, num_envs: int):
        self.pool = _native().EnvPool(config.SerializeToString(), num_envs, packaged_assets())
        self.spec = pb.EnvSpec.FromString(self.pool.spec())

    def reset(self, seeds: list[int], tissue: str) -> None:
        self.pool.reset(seeds, tissue)

    def send(self, actions: np.ndarray, env_ids: list[int], reset_seeds: list[int]) -> None:
        self.pool.send(actions, env_ids, reset_seeds)

    def recv(self, batch_size: int):
        (observation, rewards, terminated, truncated, infos), env_ids = self.pool.recv(batch_size)
        return observation, rewards, terminated, truncated, [pb.Info.FromString(i) for i in infos], env_ids

    def close(self) -> None:
        self.pool.close()


class GrpcVectorEnv:
    def __init__(self, config: pb.EnvConfig, num_envs: int, connection: _Connection):
        self.connection = connection
        self.env_id = None
        self.pending = None
        try:
            request = pb.CreateVectorEnvRequest(config=config, num_envs=num_envs)
            created = connection.call("CreateVectorEnv", request, wait=True)
        except BaseException:
            self.close()
            raise
        self.env_id, self.spec, self.num_envs = created.env_id, created.spec, created.num_envs

    def reset(self, seeds: list[int], tissue: str):
        request = pb.VectorResetRequest(env_id=self.env_id, seeds=seeds, options=pb.ResetOptions(tissue=tissue))
        r = self.connection.call("VectorReset", request)
        return _tensors(r.observation), list(r.infos)

    def send(self, actions: np.ndarray, reset_seeds: list[int]) -> None:
        if self.pending is not None:
            raise TissueScanError("a step is already in flight: call recv() first")
        tensor = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=list(actions.shape), data=actions.astype("<f4").tobytes())
        request = pb.VectorStepRequest(env_id=self.env_id, actions=tensor, reset_seeds=reset_seeds)
        self.pending = self.connection.start("VectorStep", request)

    def recv(self):
        if self.pending is None:
            raise TissueScanError("no step in flight: call send() first")
        future, self.pending = self.pending, None
        r = self.connection.finish(future)
        terminated = np.array(r.terminated, dtype=np.bool_)
        truncated = np.array(r.truncated, dtype=np.bool_)
        rewards = np.array(r.rewards, dtype=np.float64)
        return _tensors(r.observation), rewards, terminated, truncated, list(r.infos)

    def close(self) -> None:
        self.connection.close(self.env_id)
        self.env_id = None
