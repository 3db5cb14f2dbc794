"""Test node: a link that loses one message.

Forwards every `input` message unchanged to `output`, except the first one at
step STEP (metadata `step`), which it drops, as dora dropped vlm-prefix's
`prefix` once in CI (docs/reliability.md). The loop behind it must recover
on its own: the chunk broker asks again for a plan left open longer than
REASK_MS. Each dropped message is written as one line to DROPPED.
"""

from __future__ import annotations

import os

from dora import Node


def main() -> None:
    step = int(os.environ.get("STEP", "0"))
    dropped_log = os.environ.get("DROPPED", "")
    lost = False
    node = Node()
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT" or event["id"] != "input":
            continue
        meta = dict(event.get("metadata") or {})
        meta.pop("timestamp", None)
        if not lost and meta.get("step") == step:
            lost = True
            if dropped_log:
                with open(dropped_log, "a", encoding="utf-8") as f:
                    f.write(f"episode {meta.get('episode')} step {step}\n")
            continue
        node.send_output("output", event["value"], meta)


if __name__ == "__main__":
    main()
