"""Stand-in for dora-hub's opencv-video-capture: on every `tick` it sends
`image` exactly as that node does (the tick's metadata without `timestamp`,
plus encoding / width / height / primitive; a flat uint8 array, bgr8 by
default or jpeg/png bytes). The picture is a fixed synthetic scene with a
moving square, so frames differ."""

from __future__ import annotations

import io
import os

import numpy as np
import pyarrow as pa
from dora import Node
from PIL import Image

W = int(os.environ.get("IMAGE_WIDTH", "160"))
H = int(os.environ.get("IMAGE_HEIGHT", "120"))
ENCODING = os.environ.get("ENCODING", "bgr8")


def frame(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.linspace(40, 200, W, dtype=np.uint8)[None, :]
    img[..., 1] = 90
    x = (i * 3) % (W - 20)
    img[H // 2 - 10 : H // 2 + 10, x : x + 20] = (20, 200, 240)  # BGR
    return img


def main() -> None:
    node = Node()
    i = 0
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT" or event["id"] != "tick":
            continue
        bgr = frame(i)
        i += 1
        metadata = dict(event["metadata"])
        metadata.pop("timestamp", None)
        metadata["encoding"] = ENCODING
        metadata["width"] = W
        metadata["height"] = H
        metadata["primitive"] = "image"
        if ENCODING == "rgb8":
            data = bgr[..., ::-1].copy()
        elif ENCODING in ("jpeg", "png"):
            buf = io.BytesIO()
            Image.fromarray(np.ascontiguousarray(bgr[..., ::-1])).save(buf, format="JPEG" if ENCODING == "jpeg" else "PNG")
            data = np.frombuffer(buf.getvalue(), np.uint8)
        else:
            data = bgr
        node.send_output("image", pa.array(data.ravel()), metadata)


if __name__ == "__main__":
    main()
