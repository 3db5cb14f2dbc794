"""Load a unimpa-recorded dataset with LeRobot's own `LeRobotDataset`.

Not run in CI (LeRobot pulls in torch, ~7 GB). By hand:

    python3 -m venv /tmp/lrvenv && /tmp/lrvenv/bin/pip install lerobot==0.4.4
    HF_HUB_OFFLINE=1 /tmp/lrvenv/bin/python tests/python/load_with_lerobot.py data/demo

Checks that LeRobot reads every episode and frame, the task strings (pandas
index of tasks.parquet), the stats, and one sample's feature shapes.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset  # noqa: E402


def main(root: str) -> int:
    info = json.loads((Path(root) / "meta/info.json").read_text())
    ds = LeRobotDataset("local/unimpa", root=root)
    assert ds.num_episodes == info["total_episodes"], (ds.num_episodes, info["total_episodes"])
    assert ds.num_frames == info["total_frames"], (ds.num_frames, info["total_frames"])
    item = ds[min(100, ds.num_frames - 1)]
    for key, feat in info["features"].items():
        if feat["dtype"] == "image":
            h, w, c = feat["shape"]
            assert tuple(item[key].shape) == (c, h, w), (key, item[key].shape)
        elif key in item and feat["shape"] != [1]:
            assert tuple(item[key].shape) == tuple(feat["shape"]), (key, item[key].shape)
    assert item["task"] in set(ds.meta.tasks.index), item["task"]
    print(
        f"OK: lerobot (codebase {CODEBASE_VERSION}) loaded {ds.num_episodes} episodes, "
        f"{ds.num_frames} frames, {len(ds.meta.tasks)} tasks; sample task {item['task']!r}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
