"""Step throughput as a Python user gets it: ``python -m tissue_scan_gym.bench MODE``.

Modes: ``single`` (``gym.make``, one env), ``sync`` (``gym.make_vec`` with SyncVectorEnv over
``--sessions`` single envs), ``vector`` (the vector env, ``vectorization_mode=
"vector_entry_point"``), each in this process (the native backend) or, with a ``-grpc`` suffix,
through the process's embedded server; ``vector-learner`` and ``vector-overlap``: the native
vector env beside a learner that computes for ``--learner-ms`` per step (holding the GIL), first
one after the other (``step``), then overlapped (``send``, learn, ``recv``); the same with a
``-wait`` suffix: a learner that waits ``--learner-ms`` for its accelerator instead (a sleep,
the GIL and both cores free, as a GPU learner's step looks from the CPU); ``pool`` and
``pool-learner``: ``TissueScanEnvPool``'s asynchronous loop (receive the first ``--batch-size``
environments to finish, send them their next actions), alone or beside the learner's share of
its compute; and ``pybullet``: the
paper's simulator as a peer, the same work per step
in PyBullet (TinyRenderer ``getCameraImage`` at the wrist camera, 240x240-style RGB + depth, of
the liver's 20k-triangle collider mesh, plus one closest-point query of the probe). Prints one
JSON object. ``tissue-scan bench --wire python...`` runs it against a server it starts.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np


def motion(start: np.ndarray, t: np.ndarray | int) -> np.ndarray:
    """The benchmark's scripted motion (as `tissue-scan bench`): circles descending onto the
    surface. `start` [..., 3], `t` steps since the episode's start."""
    a = np.asarray(t, dtype=np.float32) / 8.0
    offset = np.stack([0.02 * np.cos(a), 0.02 * np.sin(a), -0.002 * np.asarray(t, dtype=np.float32)], axis=-1)
    return (start + offset).astype(np.float32)


# Each bench returns (steps, seconds), timed from just after the environments exist (first
# reset included), as `tissue-scan bench` times its in-process and Rust client runs.


def bench_single(args) -> tuple[int, float]:
    import gymnasium as gym

    import tissue_scan_gym  # noqa: F401 (registers the env)

    env = gym.make("TissueScan-v0", task="raster", tissue="all", image_size=args.image_size, **backend(args))
    begin = time.perf_counter()
    seed = 0
    obs, _ = env.reset(seed=seed)
    start, t = obs["position"], 0
    for _ in range(args.steps):
        obs, _, _, truncated, _ = env.step(motion(start, t))
        t += 1
        if truncated:
            seed += 1000
            obs, _ = env.reset(seed=seed)
            start, t = obs["position"], 0
    elapsed = time.perf_counter() - begin
    env.close()
    return args.steps, elapsed


def backend(args) -> dict:
    """The backend arguments of the mode: native, or gRPC (to --address, else the embedded server)."""
    if args.mode.endswith("-grpc") or args.address:
        return dict(backend="grpc", address=args.address)
    return dict(backend="native")


def learn(milliseconds: float, wait: bool = False) -> None:
    """A learner's step as the environments see it: this thread computing (holding the GIL and
    a core), or with ``wait`` waiting for an accelerator (neither)."""
    if wait:
        time.sleep(milliseconds / 1000)
        return
    end = time.perf_counter() + milliseconds / 1000
    while time.perf_counter() < end:
        pass


def bench_vector(args, mode: str, learner: str | None = None, wait: bool = False) -> tuple[int, float]:
    import gymnasium as gym

    import tissue_scan_gym  # noqa: F401

    envs = gym.make_vec(
        "TissueScan-v0",
        num_envs=args.sessions,
        vectorization_mode=mode,
        task="raster",
        tissue="all",
        image_size=args.image_size,
        **backend(args),
    )
    begin = time.perf_counter()
    obs, _ = envs.reset(seed=0)
    start, t = obs["position"].copy(), np.zeros(args.sessions, dtype=np.int64)
    for _ in range(args.steps):
        if learner == "overlap":
            envs.unwrapped.send(motion(start, t))
            learn(args.learner_ms, wait)
            obs, _, terminated, truncated, _ = envs.unwrapped.recv()
        else:
            obs, _, terminated, truncated, _ = envs.step(motion(start, t))
            if learner == "serial":
                learn(args.learner_ms, wait)
        t += 1
        # NEXT_STEP autoreset: the observation after the next step is a fresh episode's.
        ended = terminated | truncated
        t[ended] = -1
        restarted = t == 0
        start[restarted] = obs["position"][restarted]
    elapsed = time.perf_counter() - begin
    envs.close()
    return args.steps * args.sessions, elapsed


def bench_pool(args, learner: bool = False) -> tuple[int, float]:
    """EnvPool's asynchronous loop: receive the first ``--batch-size`` environments to finish,
    (with ``learner``: compute for the learner's share of a vector step, ``--learner-ms`` x
    batch / envs, so the learner's work per environment step is ``vector-learner``'s) and send
    them their next actions."""
    import tissue_scan_gym

    batch = args.batch_size or max(1, args.sessions // 2)
    pool = tissue_scan_gym.TissueScanEnvPool(
        num_envs=args.sessions, batch_size=batch, task="raster", tissue="all", image_size=args.image_size
    )
    begin = time.perf_counter()
    pool.async_reset(seed=0)
    start = np.zeros((args.sessions, 3), dtype=np.float32)
    t = np.zeros(args.sessions, dtype=np.int64)
    # The first answers are the resets; every later one is a step.
    received, total = -args.sessions, args.steps * args.sessions
    while received < total:
        obs, _, terminated, truncated, info = pool.recv()
        ids = info["env_id"]
        received += len(ids)
        restarted = info["step"] == 0
        start[ids[restarted]] = obs["position"][restarted]
        t[ids[restarted]] = 0
        if learner:
            learn(args.learner_ms * batch / args.sessions)
        pool.send(motion(start[ids], t[ids]), ids)
        t[ids] += 1
    elapsed = time.perf_counter() - begin
    # The steps in flight are not counted; close waits for them.
    pool.close()
    return received, elapsed


def bench_pybullet(args) -> tuple[int, float]:
    import pybullet as p

    from .backend import packaged_assets

    assets = packaged_assets() or pathlib.Path(__file__).resolve().parents[2] / "assets" / "tissues"
    vertices, faces = read_ply(pathlib.Path(assets) / "liver.ply")
    client = p.connect(p.DIRECT)
    indices = faces.reshape(-1).tolist()
    collision = p.createCollisionShape(
        p.GEOM_MESH, vertices=vertices.tolist(), indices=indices, flags=p.GEOM_FORCE_CONCAVE_TRIMESH
    )
    visual = p.createVisualShape(p.GEOM_MESH, vertices=vertices.tolist(), indices=indices, rgbaColor=[0.8, 0.4, 0.4, 1])
    tissue = p.createMultiBody(0, collision, visual)
    probe_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.0025)
    probe_visual = p.createVisualShape(p.GEOM_SPHERE, radius=0.0025, rgbaColor=[0.9, 0.9, 0.9, 1])
    centre = (vertices.min(0) + vertices.max(0)) / 2
    top = vertices[:, 2].max()
    start = np.array([centre[0], centre[1], top + 0.03], dtype=np.float32)
    probe = p.createMultiBody(0, probe_shape, probe_visual, basePosition=start.tolist())
    # The wrist camera of `tissue-scan` (58 degrees, 9 cm above and 2.5 cm behind the tip).
    projection = p.computeProjectionMatrixFOV(fov=58, aspect=1.0, nearVal=0.01, farVal=1.0)
    t = 0
    begin = time.perf_counter()
    for _ in range(args.steps):
        tip = motion(start, t)
        tip[2] = max(tip[2], top - 0.05)
        t = (t + 1) % 150
        p.resetBasePositionAndOrientation(probe, tip.tolist(), [0, 0, 0, 1])
        # Contacts within 1 cm (the contact band; a far larger distance returns every triangle
        # and costs 40 ms a query).
        p.getClosestPoints(probe, tissue, distance=0.01)
        eye = tip + [0.0, -0.025, 0.09]
        view = p.computeViewMatrix(eye.tolist(), (tip + [0.0, 0.02, 0.0]).tolist(), [0, 1, 0])
        p.getCameraImage(args.image_size, args.image_size, view, projection, renderer=p.ER_TINY_RENDERER)
    elapsed = time.perf_counter() - begin
    p.disconnect(client)
    return args.steps, elapsed


def read_ply(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [n, 3] and triangles [m, 3] of the binary little-endian PLY `tissue-scan assets`
    writes (float x y z s t; uchar-counted uint faces)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    count = {line.split()[1]: int(line.split()[2]) for line in header if line.startswith("element")}
    properties = sum(1 for line in header if line.startswith("property float"))
    n, m = count["vertex"], count["face"]
    vertices = np.frombuffer(data, dtype="<f4", count=n * properties, offset=end).reshape(n, properties)[:, :3]
    faces = np.frombuffer(data, dtype=np.dtype([("k", "u1"), ("i", "<u4", 3)]), count=m, offset=end + n * properties * 4)
    assert (faces["k"] == 3).all(), "triangles only"
    return vertices.astype(np.float64), faces["i"].astype(np.int64)


MODES = {
    "single": bench_single,
    "single-grpc": bench_single,
    "sync": lambda a: bench_vector(a, "sync"),
    "sync-grpc": lambda a: bench_vector(a, "sync"),
    "vector": lambda a: bench_vector(a, "vector_entry_point"),
    "vector-grpc": lambda a: bench_vector(a, "vector_entry_point"),
    "vector-learner": lambda a: bench_vector(a, "vector_entry_point", "serial"),
    "vector-overlap": lambda a: bench_vector(a, "vector_entry_point", "overlap"),
    "vector-learner-wait": lambda a: bench_vector(a, "vector_entry_point", "serial", wait=True),
    "vector-overlap-wait": lambda a: bench_vector(a, "vector_entry_point", "overlap", wait=True),
    "pool": bench_pool,
    "pool-learner": lambda a: bench_pool(a, learner=True),
    "pybullet": bench_pybullet,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=list(MODES))
    parser.add_argument("--address", help="host:port of a running server (gRPC; default: in this process)")
    parser.add_argument("--image-size", "--size", dest="image_size", type=int, default=240, help="wrist image side")
    parser.add_argument("--steps", type=int, default=1000, help="steps per environment")
    parser.add_argument("--sessions", type=int, default=8, help="environments (sync, vector), as tissue-scan bench --sessions")
    parser.add_argument("--envs", dest="sessions", type=int, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    parser.add_argument("--learner-ms", type=float, default=2.0, help="the learner's compute (or wait) per vector step (vector-learner, vector-overlap, their -wait forms, pool-learner)")
    parser.add_argument("--batch-size", type=int, default=0, help="environments per recv (pool; default: half of --sessions)")
    args = parser.parse_args()
    steps, elapsed = MODES[args.mode](args)
    print(json.dumps({"mode": args.mode, "size": args.image_size, "steps": steps, "steps_per_s": steps / elapsed}))


if __name__ == "__main__":
    main()
