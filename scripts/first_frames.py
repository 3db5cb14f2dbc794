#!/usr/bin/env python3
"""The first frame of the first episodes of a LeRobot-format dataset, as one PNG:
one column per episode, one row per camera. Shows what a dataset's scenes look
like, e.g. the draws of `unimpa data generate --randomize`.

  python3 scripts/first_frames.py DATASET --out PNG [--episodes 6] [--scale 2]

Episodes are taken in file order (their first frame, frame_index 0); the image
columns are the features of dtype "image" in meta/info.json, in that order.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path


def image_keys(info: dict) -> list[str]:
    return [k for k, f in info.get("features", {}).items() if f.get("dtype") == "image"]


def first_frames(root: Path, episodes: int) -> tuple[list[str], list[int], list[list]]:
    """(camera keys, episode indices, frames[camera][episode] as PIL images)."""
    import pyarrow.parquet as pq
    from PIL import Image

    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise SystemExit(f"{root}: no meta/info.json; is this a LeRobot dataset (unimpa data generate --out DIR)?")
    keys = image_keys(json.loads(info_path.read_text()))
    if not keys:
        raise SystemExit(f"{info_path}: no feature of dtype \"image\"")
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise SystemExit(f"{root}/data: no chunk-*/file-*.parquet")
    eps: list[int] = []
    frames: list[list] = [[] for _ in keys]
    for f in files:
        t = pq.read_table(f, columns=keys + ["episode_index", "frame_index"])
        ep, fr = t.column("episode_index").to_pylist(), t.column("frame_index").to_pylist()
        cols = [t.column(k) for k in keys]
        for i, (e, n) in enumerate(zip(ep, fr)):
            if n != 0 or e in eps:
                continue
            eps.append(e)
            for c, col in enumerate(cols):
                cell = col[i].as_py()
                data = cell["bytes"] if isinstance(cell, dict) else cell
                frames[c].append(Image.open(io.BytesIO(data)).convert("RGB"))
            if len(eps) == episodes:
                return keys, eps, frames
    return keys, eps, frames


def tile(frames: list[list], scale: int):
    from PIL import Image

    w, h = frames[0][0].size
    out = Image.new("RGB", (w * len(frames[0]), h * len(frames)))
    for r, row in enumerate(frames):
        for c, im in enumerate(row):
            out.paste(im, (c * w, r * h))
    return out.resize((out.width * scale, out.height * scale), Image.NEAREST) if scale != 1 else out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--scale", type=int, default=2)
    a = ap.parse_args()
    if a.episodes < 1 or a.scale < 1:
        raise SystemExit("--episodes and --scale must be >= 1")
    keys, eps, frames = first_frames(a.dataset, a.episodes)
    if not eps:
        raise SystemExit(f"{a.dataset}: no episode with a frame_index 0")
    tile(frames, a.scale).save(a.out)
    print(f"{a.out}: episodes {eps} x cameras {keys}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
