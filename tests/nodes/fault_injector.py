"""Test node: forwards `action` unchanged and, at step 3 of every episode,
first sends four malformed copies (each a different fault) to the same port.

A node behind it (dataset-recorder) must drop each malformed copy with its
own error and keep the good action that follows, so the dataset comes out
identical to a run without faults.
"""

from __future__ import annotations

import pyarrow as pa
from dora import Node

FAULT_STEP = 3


def faults(value: pa.Array, meta: dict) -> list[tuple[str, pa.Array, dict]]:
    """The malformed variants of one good action message."""
    ids = {k: meta[k] for k in ("episode", "step", "task") if k in meta}
    vals = value.to_pylist()
    return [
        ("wrong_shape", pa.array(vals + [0.0, 0.0, 0.0], type=pa.float32()), {**ids, "dtype": "float32", "shape": [7]}),
        ("nan", pa.array([float("nan")] + vals[1:], type=pa.float32()), {**ids, "dtype": "float32", "shape": [4]}),
        ("wrong_dtype", pa.array([1, 2, 3, 4], type=pa.int64()), {**ids, "dtype": "int64", "shape": [4]}),
        ("missing_shape", pa.array(vals + [0.5], type=pa.float32()), {**ids, "dtype": "float32"}),
    ]


def main() -> None:
    node = Node()
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT" or event["id"] != "action":
            continue
        meta = dict(event.get("metadata") or {})
        meta.pop("timestamp", None)
        if meta.get("step") == FAULT_STEP:
            for _name, arr, m in faults(event["value"], meta):
                node.send_output("action", arr, m)
        node.send_output("action", event["value"], meta)


if __name__ == "__main__":
    main()
