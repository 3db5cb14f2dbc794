"""Test node: sends camera views for 3 steps of episode 0 to a
`vjepa-encoder`, with malformed images mixed into step 1 (each a different
fault), then waits for the encoder's `features` and writes one JSON line per
message (episode, step, shape metadata, element count, all finite) to env
DUMP. The encoder must drop each fault with its own error and still answer
every complete step. Started by one timer tick; exits after 3 answers (or
30 s), so the encoder never races its own exit.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pyarrow as pa
from dora import Node

SIZE = 40
STEPS = 3


def good(step: int, view: int) -> tuple[pa.Array, dict]:
    rng = np.random.default_rng(step * 10 + view)
    img = rng.integers(0, 256, size=SIZE * SIZE * 3, dtype=np.uint8)
    meta = {"episode": 0, "step": step, "encoding": "rgb8", "width": SIZE, "height": SIZE}
    return pa.array(img), meta


def faults(step: int) -> list[tuple[str, pa.Array, dict]]:
    arr, meta = good(step, 0)
    return [
        ("wrong_size", arr, {**meta, "width": SIZE + 1}),
        ("empty", pa.array(np.zeros(0, dtype=np.uint8)), meta),
        ("not_uint8", pa.array(np.zeros(SIZE * SIZE * 3, dtype=np.float32)), meta),
        ("no_step", arr, {k: v for k, v in meta.items() if k != "step"}),
    ]


def send_all(node: Node) -> None:
    for step in range(STEPS):
        if step == 1:
            for _name, arr, meta in faults(step):
                node.send_output("image_main", arr, meta)
        for view, port in enumerate(["image_main", "image_wrist"]):
            arr, meta = good(step, view)
            node.send_output(port, arr, meta)


def main() -> None:
    node = Node()
    sent, answers, deadline = False, 0, time.time() + 30
    with open(os.environ["DUMP"], "w", encoding="utf-8") as out:
        while answers < STEPS and time.time() < deadline:
            event = node.next(timeout=1.0)
            if event is None:
                continue
            if event["type"] == "STOP":
                break
            if event["type"] != "INPUT":
                continue
            if event["id"] == "tick" and not sent:
                send_all(node)
                sent = True
            elif event["id"] == "features":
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
                answers += 1


if __name__ == "__main__":
    main()
