"""Drives the scripted expert through a running TissueScan server via the gymnasium package,
prints its scores per task, and saves example frames. Used by scripts/run-all.sh."""
import argparse
import pathlib
import struct
import zlib

import gymnasium as gym
import numpy as np

import tissue_scan_gym  # noqa: F401  (registers TissueScan-v0)

TASKS = [
    ("contour", "liver", False, 95.9),
    ("raster", "liver", False, 88.1),
    ("raster", "all", False, 85.2),
    ("contour", "liver", True, None),
    ("raster", "liver", True, None),
]


def write_png(path: pathlib.Path, rgb: np.ndarray) -> None:
    """A minimal RGB8 PNG writer (no imaging dependency needed)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))
    chunk = lambda kind, data: struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--address", required=True)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/expert"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{'task':8} {'tissue':7} {'dynamic':8} {'episodes':>8} {'score':>7} {'coverage':>9} {'penalty':>8} {'paper':>6}")
    for task, tissue, dynamic, paper in TASKS:
        env = gym.make("TissueScan-v0", task=task, tissue=tissue, dynamic=dynamic, render_mode="rgb_array", address=args.address)
        finals = []
        for episode in range(args.episodes):
            obs, info = env.reset(seed=episode)
            if episode == 0:
                write_png(args.out / f"{task}_{tissue}{'_dynamic' if dynamic else ''}_wrist_start.png", obs["rgb"])
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(env.unwrapped.expert_action())
                done = terminated or truncated
            if episode == 0:
                write_png(args.out / f"{task}_{tissue}{'_dynamic' if dynamic else ''}_overview_end.png", env.render())
            finals.append(info)
        env.close()
        mean = lambda key: sum(f[key] for f in finals) / len(finals)
        print(f"{task:8} {tissue:7} {str(dynamic):8} {len(finals):8d} {mean('score'):7.2f} {mean('coverage'):9.2f} {mean('penalty'):8.2f} {paper if paper else '-':>6}")
    print(f"example frames in {args.out}/")


if __name__ == "__main__":
    main()
