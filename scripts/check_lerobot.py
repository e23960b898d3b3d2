"""Loads a LeRobot v3.0 export of ours with lerobot's own LeRobotDataset, offline.

Usage: python scripts/check_lerobot.py EXPORT_DIR EXPECTED_FRAMES EXPECTED_EPISODES

Needs the `lerobot` package (it brings torch and about 8 GB of dependencies, so the test
suite's set-up does not install it; `tests/integration/ingest.rs` runs this script when
ALLDAYNAV_LEROBOT_PYTHON names a Python that has it). Prints "ok FRAMES EPISODES TASKS".
"""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

root, frames, episodes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ds = LeRobotDataset("alldaynav/export", root=root)
assert ds.num_frames == frames, (ds.num_frames, frames)
assert ds.num_episodes == episodes, (ds.num_episodes, episodes)
for i in range(0, ds.num_frames, 11):
    item = ds[i]
    image = item["observation.image"]
    assert tuple(image.shape) == (3, 96, 128), tuple(image.shape)
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    assert tuple(item["observation.state"].shape) == (3,)
    assert tuple(item["action"].shape) == (3,)
    assert isinstance(item["task"], str) and item["task"], item["task"]
    episode = int(item["episode_index"])
    assert item["task"] in ds.meta.episodes[episode]["tasks"], (item["task"], episode)
print("ok", ds.num_frames, ds.num_episodes, len(ds.meta.tasks))
