"""Test sink: summarises a metaworld-sim run into a JSON file.

Inputs `episode` (sim/episode) and `image_corner4` (sim/image_corner4);
writes {episodes, successes, frames, image_shape, ...} to the path in env
SUMMARY when the run ends (end_of_run or the dataflow stops).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from dora import Node


def describe(value) -> object:
    """Python type names of a metadata value (lists element-wise)."""
    if isinstance(value, list):
        return [type(value).__name__, sorted({type(v).__name__ for v in value})]
    return type(value).__name__


def main() -> int:
    """dora entry point."""
    out = os.environ.get("SUMMARY", "")
    if not out:
        print(
            "[episode-sink] error: env SUMMARY (output path) is not set",
            file=sys.stderr,
        )
        return 2
    summary = {
        "episodes": 0,
        "successes": 0,
        "results": [],
        "frames": 0,
        "image_shape": None,
        "image_metadata_types": None,
        "frames_per_s": None,
        "steps_per_s_in_episodes": None,
        "end_of_run": False,
        "cwd": os.getcwd(),
    }
    first_frame = last_frame = episode_start = None
    episode_time = 0.0
    episode_steps = 0
    node = Node()
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT":
            continue
        meta = event.get("metadata") or {}
        if event["id"] == "image_corner4":
            now = time.perf_counter()
            first_frame = now if first_frame is None else first_frame
            last_frame = now
            summary["frames"] += 1
            if summary["image_shape"] is None:
                summary["image_shape"] = meta.get("shape")
                summary["image_metadata_types"] = {
                    k: describe(v) for k, v in meta.items()
                }
                summary["image_len"] = len(event["value"])
                summary["image_arrow_type"] = str(event["value"].type)
        elif event["id"] == "episode":
            name = event["value"].to_pylist()[0]
            if name == "reset":
                episode_start = time.perf_counter()
            elif name == "done":
                summary.setdefault(
                    "done_metadata_types", {k: describe(v) for k, v in meta.items()}
                )
                if episode_start is not None:
                    episode_time += time.perf_counter() - episode_start
                    episode_steps += int(meta.get("steps", 0))
                summary["episodes"] += 1
                summary["successes"] += int(bool(meta.get("success")))
                summary["results"].append(
                    {k: meta.get(k) for k in ("task", "episode", "success", "steps")}
                )
            elif name == "end_of_run":
                summary["end_of_run"] = True
                break
    if summary["frames"] > 1:
        summary["frames_per_s"] = (summary["frames"] - 1) / (last_frame - first_frame)
    if episode_time > 0:
        summary["steps_per_s_in_episodes"] = episode_steps / episode_time
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"[episode-sink] wrote {out}: {summary['successes']}/{summary['episodes']} "
        f"successes, {summary['frames']} frames",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
