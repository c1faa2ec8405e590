"""Recorded demonstrations and DAgger datasets open in LeRobot's own loader (`LeRobotDataset`),
frame for frame what pyarrow and Pillow read, memory windows included.

lerobot pulls PyTorch (several GB), so it is not in the default test venv: this module is
skipped there and run by `scripts/check-lerobot.sh`, which sets TISSUESCAN_REQUIRE_LEROBOT=1 so
that a missing lerobot fails instead of skipping.
"""
import io
import json
import os
import pathlib
import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from conftest import workspace_bin

if os.environ.get("TISSUESCAN_REQUIRE_LEROBOT") != "1":
    pytest.importorskip(
        "lerobot", reason="lerobot is not in the test venv (it pulls PyTorch): run `bash scripts/check-lerobot.sh`"
    )
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

STEPS = 6
SIZE = 32


def mact(*args: str) -> None:
    binary = workspace_bin("mact")
    done = subprocess.run([str(binary), *args], capture_output=True, text=True)
    assert done.returncode == 0, f"mact {' '.join(args)}: {done.stderr}"


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("lerobot") / "demos"
    mact("collect", "--task", "raster", "--tissue", "liver", "--episodes", "3", "--image-size", str(SIZE),
         "--max-episode-steps", str(STEPS), "--out", str(out))
    return out


def open_dataset(root: pathlib.Path, **kwargs) -> LeRobotDataset:
    # repo_id names the dataset; with root given nothing is fetched from the Hub.
    return LeRobotDataset("tissuescan/local", root=root, **kwargs)


def check_frames_match_our_reading(root: pathlib.Path) -> LeRobotDataset:
    info = json.loads((root / "meta" / "info.json").read_text())
    ds = open_dataset(root)
    assert (len(ds), ds.num_episodes, ds.fps) == (info["total_frames"], info["total_episodes"], info["fps"])
    assert set(ds.features) == set(info["features"])
    frames = pq.read_table(root / "data").to_pylist()
    for row in (frames[0], frames[-1]):
        item = ds[row["index"]]
        rgb = np.asarray(Image.open(io.BytesIO(row["observation.images.wrist_rgb"])))
        assert item["observation.images.wrist_rgb"].shape == (3, SIZE, SIZE)
        np.testing.assert_allclose(item["observation.images.wrist_rgb"].permute(1, 2, 0).numpy() * 255, rgb, atol=1e-3)
        depth = np.asarray(Image.open(io.BytesIO(row["observation.images.wrist_depth"])))
        # LeRobot reads the 16-bit PNG as int16: exact while depths stay below 32.8 m.
        assert np.array_equal(item["observation.images.wrist_depth"][0].numpy().astype(np.int64), depth.astype(np.int64))
        np.testing.assert_array_equal(item["action"].numpy(), np.float32(row["action"]))
        np.testing.assert_array_equal(item["observation.state"].numpy(), np.float32(row["observation.state"]))
        assert (int(item["episode_index"]), int(item["frame_index"])) == (row["episode_index"], row["frame_index"])
        assert item["task"] == "raster"
    return ds


def test_lerobot_opens_recorded_demonstrations(demos: pathlib.Path):
    check_frames_match_our_reading(demos)


def test_lerobot_serves_memory_windows_and_action_chunks(demos: pathlib.Path):
    """What a MACT user asks LeRobot for: the last T frames and the next K actions, padded at
    the episode's edges."""
    dt = 1 / open_dataset(demos).fps
    ds = open_dataset(demos, delta_timestamps={
        "observation.images.wrist_rgb": [-2 * dt, -dt, 0.0],
        "action": [0.0, dt, 2 * dt],
    })
    first = ds[1]  # the second frame of episode 0
    assert first["observation.images.wrist_rgb"].shape == (3, 3, SIZE, SIZE)
    assert first["observation.images.wrist_rgb_is_pad"].tolist() == [True, False, False]
    assert first["action"].shape == (3, 3)
    last = ds[STEPS - 1]  # the last frame of episode 0
    assert last["action_is_pad"].tolist() == [False, True, True]
    np.testing.assert_array_equal(last["observation.images.wrist_rgb"][2].numpy(),
                                  open_dataset(demos)[STEPS - 1]["observation.images.wrist_rgb"].numpy())


def test_lerobot_opens_a_dagger_dataset(demos: pathlib.Path, tmp_path: pathlib.Path):
    run = tmp_path / "run"
    mact("train", "--data", str(demos), "--out", str(run), "--T", "2", "--K", "3", "--input-size", str(SIZE),
         "--d-model", "32", "--backbone-width", "4", "--batch-size", "4", "--max-steps", "2", "--val-every", "0")
    out = tmp_path / "dagger"
    mact("dagger", "--run", str(run), "--weights", "last", "--out", str(out), "--rounds", "1", "--episodes", "2",
         "--retrain-steps", "2", "--val-episodes", "1")
    ds = check_frames_match_our_reading(out / "data")
    assert ds.num_episodes == 2
    item = ds[0]
    assert item["action.expert_chunk"].shape == (3, 3), "the expert's K-step chunk label"
    assert int(item["dagger.round"]) == 0
    assert item["dagger.expert_acted"].dtype.is_floating_point is False
    assert item["action.executed"].shape == (3,)
