#!/usr/bin/env python3
"""rerun-view: a dora node that shows a running graph in the Rerun viewer.

The input's id says how it is shown, as in dora-hub's `dora-rerun`:

- `image_*`: an rgb8 image (uint8 values with `width`/`height` metadata, the
  dora-hub convention the sim follows) -> `rr.Image` at entity `image_*`;
- `text_*`: text -> `rr.TextLog`;
- `series_*`: numbers -> one `rr.Scalars` per value at `series_*/<i>` (an
  action [4] gives 4 lines, an action chunk [K, 4] gives K x 4).

Every entry is stamped on the timelines `step` and `episode` from the
message's metadata (the sim's ids that every node carries), so the viewer
scrubs by control step.

Why not `dora-rerun` itself: its newest release on PyPI (0.5.0) is built on
dora-node-api 0.5 and cannot register with the dora 1.1 daemon this project
runs ("failed to send register request to dora-daemon: server disconnected
unexpectedly"), and building it against 1.1 compiles the whole Rerun SDK.

Env:
  RRD   path of a recording file to write instead of opening a viewer (empty:
        spawn the viewer; it needs a display and the `rerun` binary of rerun-sdk)
  APP_ID  the recording's application id (default unimpa)

A malformed message (wrong type, an image whose size does not match its
metadata) is logged and dropped; the node keeps running.
"""

from __future__ import annotations

import os
import sys


def _log(msg: str) -> None:
    print(f"rerun-view: {msg}", file=sys.stderr, flush=True)


class BadInput(ValueError):
    pass


def _int(metadata: dict, key: str) -> int | None:
    v = metadata.get(key)
    if isinstance(v, bool) or v is None:
        return None
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


class RerunView:
    """Turns dora inputs into Rerun log calls (`rr` is the rerun module, or a stand-in in tests)."""

    def __init__(self, rr, rrd: str | None, app_id: str = "unimpa"):
        self.rr = rr
        rr.init(app_id, spawn=not rrd)
        if rrd:
            rr.save(rrd)
        # The SDK's first log call sets itself up lazily: 0.26 s here idle, 1.5 s on
        # 2 loaded cores, long enough for a 12-step episode to overflow a queue of 10
        # (CI lost step 0 that way). One static log now, before the node registers
        # with dora, pays that cost before any message waits on it.
        rr.log("recording", rr.TextDocument(f"unimpa live view ({app_id})"), static=True)
        self.logged = 0
        self.dropped = 0

    def on_input(self, input_id: str, value, metadata: dict) -> None:
        import numpy as np

        rr = self.rr
        step, episode = _int(metadata, "step"), _int(metadata, "episode")
        if step is not None:
            rr.set_time("step", sequence=step)
        if episode is not None:
            rr.set_time("episode", sequence=episode)
        if input_id.startswith("image"):
            w, h = _int(metadata, "width"), _int(metadata, "height")
            enc = metadata.get("encoding", "rgb8")
            if enc != "rgb8" or w is None or h is None:
                raise BadInput(f"input '{input_id}': expected rgb8 with width/height metadata, got encoding {enc!r} {w}x{h}")
            a = np.asarray(value.to_numpy(zero_copy_only=False))
            if a.dtype != np.uint8 or a.size != w * h * 3:
                raise BadInput(f"input '{input_id}': {a.size} values of {a.dtype}, expected {h}x{w}x3 uint8")
            rr.log(input_id, rr.Image(a.reshape(h, w, 3)))
        elif input_id.startswith("text"):
            for s in value.to_pylist():
                if s is not None:
                    rr.log(input_id, rr.TextLog(str(s)))
        elif input_id.startswith("series"):
            a = np.asarray(value.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1)
            if not np.all(np.isfinite(a)):
                raise BadInput(f"input '{input_id}': non-finite values")
            for i, x in enumerate(a):
                rr.log(f"{input_id}/{i}", rr.Scalars(float(x)))
        else:
            raise BadInput(f"input '{input_id}': the id must start with image, text or series")
        self.logged += 1


def main() -> int:
    import rerun as rr
    from dora import Node

    rrd = os.environ.get("RRD", "").strip() or None
    view = RerunView(rr, rrd, os.environ.get("APP_ID", "unimpa"))
    _log(f"writing {rrd}" if rrd else "viewer spawned")
    node = Node()
    for event in node:
        if event["type"] == "INPUT":
            try:
                view.on_input(event["id"], event["value"], event.get("metadata") or {})
            except (BadInput, ValueError, TypeError) as exc:
                view.dropped += 1
                _log(f"dropped: {exc}")
        elif event["type"] == "STOP":
            break
    rr.disconnect()
    _log(f"logged {view.logged} messages, dropped {view.dropped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
