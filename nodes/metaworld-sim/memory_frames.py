"""The frames behind the memory's retrievals, for the rollout video (``MEMORY_FRAMES``).

The action-prior node tags each answer with the bank entry it matched best
(``match_episode``, ``match_t``: the bank episode and frame; a bank built from a
dataset numbers its episodes by the dataset's ``episode_index``). Given that
dataset's directory, :class:`MemoryFrames` finds the frame's image in its parquet
files so the video can show what the memory retrieved next to what the robot sees.

Only the episode/frame columns are read up front; an image is read from its row
group (one episode, ~25 ms) when asked for, and the last few row groups are kept.
"""

from __future__ import annotations

import io
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

VIEW = "observation.images.corner4"
# Row groups kept decoded (a rollout's matches mostly come from a few episodes).
CACHE = 8


class MemoryFramesError(ValueError):
    """MEMORY_FRAMES does not name a readable LeRobot dataset."""


class MemoryFrames:
    def __init__(self, root: str | Path, view: str = VIEW):
        import pyarrow.parquet as pq

        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise MemoryFramesError(
                f"MEMORY_FRAMES={str(root)!r}: no meta/info.json there; set it to the LeRobot dataset the bank was built from"
            )
        try:
            info = json.loads(info_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise MemoryFramesError(f"MEMORY_FRAMES={str(root)!r}: meta/info.json is not readable JSON ({exc})") from exc
        if view not in info.get("features", {}):
            raise MemoryFramesError(f"MEMORY_FRAMES={str(root)!r}: the dataset has no feature {view!r}")
        self.view = view
        # (episode_index, frame_index) -> (file, row group, row in the group)
        self._where: dict[tuple[int, int], tuple[Path, int, int]] = {}
        files = sorted((self.root / "data").glob("*/*.parquet"))
        if not files:
            raise MemoryFramesError(f"MEMORY_FRAMES={str(root)!r}: no parquet files under data/")
        for f in files:
            pf = pq.ParquetFile(f)
            for g in range(pf.metadata.num_row_groups):
                cols = pf.read_row_group(g, columns=["episode_index", "frame_index"])
                eps = cols.column("episode_index").to_numpy()
                ts = cols.column("frame_index").to_numpy()
                for i, (e, t) in enumerate(zip(eps, ts)):
                    self._where[(int(e), int(t))] = (f, g, i)
        self._groups: OrderedDict[tuple[Path, int], list] = OrderedDict()

    def __len__(self) -> int:
        return len(self._where)

    def frame(self, episode: int, t: int) -> np.ndarray | None:
        """The view's image (H x W x 3 uint8) of frame ``t`` of ``episode``; None if the
        dataset has no such frame (a bank built from another dataset, or grown online)."""
        where = self._where.get((int(episode), int(t)))
        if where is None:
            return None
        f, g, i = where
        rows = self._groups.get((f, g))
        if rows is None:
            import pyarrow.parquet as pq

            rows = pq.ParquetFile(f).read_row_group(g, columns=[self.view]).column(self.view).to_pylist()
            self._groups[(f, g)] = rows
            while len(self._groups) > CACHE:
                self._groups.popitem(last=False)
        else:
            self._groups.move_to_end((f, g))
        cell = rows[i]
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            return None
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
