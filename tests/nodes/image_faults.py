"""Test node: sends camera views for 3 steps of episode 0 to a
`vjepa-encoder`, with malformed images mixed into step 1 (each a different
fault). The encoder must drop each with its own error and still send one
`features` message per complete step. Driven by one timer tick; exits after.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from dora import Node

SIZE = 40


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


def main() -> None:
    node = Node()
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT":
            continue
        for step in range(3):
            if step == 1:
                for _name, arr, meta in faults(step):
                    node.send_output("image_main", arr, meta)
            for view, port in enumerate(["image_main", "image_wrist"]):
                arr, meta = good(step, view)
                node.send_output(port, arr, meta)
        break


if __name__ == "__main__":
    main()
