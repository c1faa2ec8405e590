# How many of a DAgger run's labelled frames say "stay still" among those that dropping only the
# idle tails kept (every frame up to an episode's last moving label). A frame moves when one of
# its K expert targets lies over 1 mm from the tip, the trainer's rule (FrameStore::drop_idle_frames).
# Usage: python count_still_labels.py DAGGER_OUT...   (needs numpy and pyarrow)
import glob
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

IDLE_MM = 1.0

for out in sys.argv[1:]:
    files = sorted(glob.glob(out + "/data/data/chunk-*/*.parquet"))
    columns = ["action.expert_chunk", "episode_index", "frame_index", "observation.state"]
    table = pa.concat_tables([pq.read_table(f, columns=columns) for f in files])
    episode = table.column("episode_index").to_numpy()
    frame = table.column("frame_index").to_numpy()
    order = np.lexsort((frame, episode))
    episode, frame = episode[order], frame[order]
    tip = np.array(table.column("observation.state").to_pylist(), float)[order][:, :3]
    chunk = np.array(table.column("action.expert_chunk").to_pylist(), float)[order]  # (n, K, 3)
    moves = (np.linalg.norm(chunk - tip[:, None, :], axis=2) * 1000 > IDLE_MM).any(axis=1)
    kept = still = 0
    still_frames = []
    for e in np.unique(episode):
        rows = np.where(episode == e)[0]
        moving = np.where(moves[rows])[0]
        length = moving[-1] + 1 if len(moving) else 0
        idle = np.where(~moves[rows[:length]])[0]
        kept += length
        still += len(idle)
        still_frames += list(frame[rows[idle]])
    median = np.median(still_frames) if still_frames else float("nan")
    print(
        f"{out}: {len(episode)} labelled frames, {kept} before the last moving label, "
        f"{still} of them still ({still / max(kept, 1):.1%}; median frame index {median:.0f})"
    )
