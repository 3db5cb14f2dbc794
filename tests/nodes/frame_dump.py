"""Test node: writes what the sim and expert really sent, one JSON line per
message (`port`, `episode`, `step`, and the float values or the SHA-256 of
the image bytes), to the path in env DUMP. A test then compares the recorded
dataset against it frame by frame.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
from dora import Node


def main() -> None:
    path = os.environ["DUMP"]
    node = Node()
    with open(path, "w", encoding="utf-8") as out:
        for event in node:
            if event["type"] == "STOP":
                break
            if event["type"] != "INPUT":
                continue
            meta = event.get("metadata") or {}
            line = {"port": event["id"], "episode": meta.get("episode"), "step": meta.get("step")}
            arr = event["value"].to_numpy(zero_copy_only=False)
            if arr.dtype == np.uint8:
                line["sha256"] = hashlib.sha256(arr.tobytes()).hexdigest()
            else:
                line["values"] = [float(v) for v in arr.astype(np.float32)]
            out.write(json.dumps(line) + "\n")
            out.flush()


if __name__ == "__main__":
    main()
