"""Stand-in for a robot arm node: integrates the commands it gets
(`action`: [dx, dy, dz, gripper] in [-1, 1], position += action * 0.01)
and reports its state on every `tick`. It records when each command came
and whether it was a safety hold, and writes a summary JSON (env SUMMARY)
when the dataflow stops."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pyarrow as pa
from dora import Node


def main() -> None:
    node = Node()
    pos = np.array([0.0, 0.6, 0.2], np.float32)
    grip = 0.0
    got: list[dict] = []
    events: list[dict] = []
    bad = 0
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT":
            continue
        now = time.time()
        if event["id"] == "tick":
            state = np.concatenate([pos, [grip]]).astype(np.float32)
            node.send_output("state", pa.array(state), {"dtype": "float32", "shape": [4]})
        elif event["id"] == "action":
            a = event["value"].to_numpy(zero_copy_only=False).astype(np.float32)
            meta = event.get("metadata") or {}
            ok = a.shape == (4,) and bool(np.isfinite(a).all()) and bool((np.abs(a) <= 1.0).all())
            bad += 0 if ok else 1
            if ok:
                pos = pos + 0.01 * a[:3]
                grip = float(a[3])
            got.append({"t": now, "hold": bool(meta.get("hold", False)), "step": meta.get("step")})
        elif event["id"] == "event":
            meta = event.get("metadata") or {}
            events.append({"t": now, "kind": meta.get("kind")})
    out = os.environ.get("SUMMARY")
    if out:
        with open(out, "w", encoding="utf-8") as f:
            json.dump({"actions": got, "events": events, "unsafe": bad}, f)


if __name__ == "__main__":
    main()
