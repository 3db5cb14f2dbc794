"""Test sink: one JSON line per `features` message (episode, step, shape
metadata, element count, whether all values are finite) to env DUMP."""

from __future__ import annotations

import json
import os

import numpy as np
from dora import Node


def main() -> None:
    node = Node()
    with open(os.environ["DUMP"], "w", encoding="utf-8") as out:
        for event in node:
            if event["type"] == "STOP":
                break
            if event["type"] != "INPUT":
                continue
            meta = event.get("metadata") or {}
            vals = event["value"].to_numpy(zero_copy_only=False)
            line = {
                "episode": meta.get("episode"),
                "step": meta.get("step"),
                "shape": meta.get("shape"),
                "n": int(vals.size),
                "finite": bool(np.isfinite(vals).all()),
            }
            out.write(json.dumps(line) + "\n")
            out.flush()


if __name__ == "__main__":
    main()
