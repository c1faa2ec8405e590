"""A dataset recorded by `mact collect` opens in the Python world: pyarrow and Pillow."""
import io
import json
import pathlib
import subprocess

import numpy as np
import pyarrow.parquet as pq
from PIL import Image

from conftest import workspace_bin


def test_pyarrow_and_pillow_read_a_recorded_dataset(tmp_path: pathlib.Path):
    mact = workspace_bin("mact")
    out = tmp_path / "demo"
    subprocess.run(
        [str(mact), "collect", "--task", "contour", "--tissue", "kidney", "--episodes", "3", "--image-size", "32", "--max-episode-steps", "6", "--out", str(out)],
        check=True, capture_output=True,
    )
    info = json.loads((out / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (3, 18, 4.0)
    frames = pq.read_table(out / "data")
    assert frames.num_rows == info["total_frames"]
    for name in info["features"]:
        assert name in frames.column_names, name
    assert sorted(set(frames.column("episode_index").to_pylist())) == [0, 1, 2]
    episodes = pq.read_table(out / "meta" / "episodes")
    assert episodes.num_rows == info["total_episodes"]
    assert set(episodes.column_names) >= {"episode_index", "length", "seed", "tissue", "score"}

    row = frames.slice(4, 1).to_pylist()[0]
    rgb = np.asarray(Image.open(io.BytesIO(row["observation.images.wrist_rgb"])))
    assert rgb.shape == tuple(info["features"]["observation.images.wrist_rgb"]["shape"]) and rgb.dtype == np.uint8
    depth = np.asarray(Image.open(io.BytesIO(row["observation.images.wrist_depth"])))
    assert depth.shape == tuple(info["features"]["observation.images.wrist_depth"]["shape"][:2])
    assert 70 <= depth[depth > 0].min() and depth.max() <= 300, "depth in millimetres within the sensor's range"
    assert len(row["observation.state"]) == 3 and len(row["action"]) == 3


def test_tasks_table_has_the_layout_lerobots_v3_loader_reads(tmp_path: pathlib.Path):
    """LeRobot v3 (lerobot 0.4.x) loads meta/tasks.parquet with pandas, names the index "task" and
    finds a frame's task as `tasks.iloc[task_index].name`; its frames carry `task_index`."""
    import pandas as pd

    mact = workspace_bin("mact")
    out = tmp_path / "demo"
    subprocess.run(
        [str(mact), "collect", "--task", "raster", "--tissue", "liver", "--episodes", "2", "--image-size", "32", "--max-episode-steps", "4", "--out", str(out)],
        check=True, capture_output=True,
    )
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    tasks.index.name = "task"
    assert list(tasks.index) == ["raster"] and list(tasks["task_index"]) == [0]
    frames = pd.read_parquet(out / "data")
    assert set(frames["task_index"]) == {0}
    assert tasks.iloc[int(frames["task_index"].iloc[0])].name == "raster"
    assert tasks.loc["raster", "task_index"] == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_tasks"] == len(tasks)


def test_a_dagger_dataset_opens_like_the_demonstrations(tmp_path: pathlib.Path):
    """`mact dagger` appends labelled episodes in the same layout: every feature of info.json is
    a column, the chunk label is (K, 3) per frame, its first target is `action`."""
    mact = workspace_bin("mact")
    demos, run, dagger = tmp_path / "demo", tmp_path / "run", tmp_path / "dagger"
    common = ["--task", "raster", "--tissue", "liver"]
    subprocess.run([str(mact), "collect", *common, "--episodes", "2", "--image-size", "32", "--max-episode-steps", "8", "--out", str(demos)], check=True, capture_output=True)
    subprocess.run([str(mact), "train", "--data", str(demos), "--out", str(run), "--input-size", "32", "--max-steps", "2", "--val-every", "0", "--K", "4"], check=True, capture_output=True)
    subprocess.run([str(mact), "dagger", "--run", str(run), "--out", str(dagger), "--rounds", "1", "--episodes", "2", "--retrain-steps", "2", "--val-episodes", "1", "--json"], check=True, capture_output=True)
    data = dagger / "data"
    info = json.loads((data / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 16)
    frames = pq.read_table(data / "data")
    for name in info["features"]:
        assert name in frames.column_names, name
    assert info["features"]["action.expert_chunk"]["shape"] == [4, 3]
    for row in frames.to_pylist():
        chunk = np.asarray(row["action.expert_chunk"], dtype=np.float32)
        assert chunk.shape == (4, 3)
        np.testing.assert_array_equal(chunk[0], np.asarray(row["action"], dtype=np.float32))
        assert row["dagger.round"] == 0
        if row["dagger.expert_acted"]:
            np.testing.assert_array_equal(row["action.executed"], row["action"])
    episodes = pq.read_table(data / "meta" / "episodes")
    assert episodes.column("seed").to_pylist() == [5000, 5001]
    assert (dagger / "rounds.csv").read_text().count("\n") == 2
