#!/usr/bin/env python3
"""Validate a LeRobotDataset v3.0 directory the way LeRobot reads it.

    python tests/python/check_lerobot_layout.py DATASET_DIR [--expect-episodes N]
        [--quick] [--strict]

Checks meta/info.json, meta/tasks.parquet (pandas index of task strings),
meta/episodes/chunk-*/file-*.parquet, data/chunk-*/file-*.parquet (column
set and arrow types per feature, PNG images of the feature's shape, global
`index` contiguous, `frame_index` restarting per episode, timestamps at
1/fps) and meta/stats.json. Exits 0 with a summary when the dataset is
valid, 1 with one line per problem otherwise. Layout details that LeRobot
itself does not need (one row group per episode, snappy, null image paths)
are warnings unless --strict. Needs pyarrow, pandas, numpy and Pillow.
"""

from __future__ import annotations

import argparse
import io
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

CODEBASE_VERSION = "v3.0"
INFO_KEYS = (
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "data_files_size_in_mb",
    "video_files_size_in_mb",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
)
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
DEFAULT_DTYPES = {"timestamp": "float32"}  # the others are int64
EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)
EPISODE_STATS = (
    "min",
    "max",
    "mean",
    "std",
    "count",
    "q01",
    "q10",
    "q50",
    "q90",
    "q99",
)
GLOBAL_STATS = ("min", "max", "mean", "std", "count", "q01", "q99")
ARROW_TYPES = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "int8": pa.int8(),
    "uint8": pa.uint8(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIMESTAMP_TOL_S = 1e-4  # LeRobot's default tolerance_s


class Fatal(Exception):
    """A problem that makes further checks meaningless."""


def template_regex(template: str) -> re.Pattern:
    """Regex matching paths made from a `{chunk_index:03d}/{file_index:03d}` template."""
    out, pos = "", 0
    for m in re.finditer(r"\{(\w+)(?::[^}]*)?\}", template):
        out += re.escape(template[pos : m.start()]) + rf"(?P<{m.group(1)}>\d+)"
        pos = m.end()
    return re.compile(out + re.escape(template[pos:]) + "$")


def flat_numbers(value: Any) -> np.ndarray | None:
    """Flatten a (nested) list of numbers; None if it is not one."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return arr.reshape(-1)


class Checker:
    """Collects problems; `fatal` stops the run, `error` and `warn` accumulate."""

    def __init__(
        self, root: Path, expect_episodes: int | None, quick: bool, strict: bool
    ):
        self.root = root
        self.expect_episodes = expect_episodes
        self.quick = quick
        self.strict = strict
        self.errors: list[str] = []
        self.warnings: list[str] = []
        self.info: dict[str, Any] = {}
        self.features: dict[str, dict] = {}
        self.tasks: pd.DataFrame | None = None
        self.episodes: pd.DataFrame | None = None
        self.episode_stats: pa.Table | None = None
        self.data: pd.DataFrame | None = None  # non-image columns, all files
        self.data_files: list[tuple[int, int, Path]] = []
        self.images_decoded = 0

    # -- reporting -----------------------------------------------------

    def error(self, message: str) -> None:
        self.errors.append(message)

    def warn(self, message: str) -> None:
        (self.errors if self.strict else self.warnings).append(message)

    def fatal(self, message: str) -> None:
        raise Fatal(message)

    # -- meta/info.json ------------------------------------------------

    def check_info(self) -> None:
        path = self.root / "meta/info.json"
        if not path.is_file():
            self.fatal(f"{path}: missing")
        try:
            info = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            self.fatal(f"{path}: not valid JSON ({exc})")
        missing = [k for k in INFO_KEYS if k not in info]
        if missing:
            self.fatal(f"meta/info.json: missing keys {missing}")
        self.info = info
        if info["codebase_version"] != CODEBASE_VERSION:
            self.fatal(
                f"meta/info.json: codebase_version is {info['codebase_version']!r}, "
                f"expected {CODEBASE_VERSION!r}"
            )
        for key in ("total_episodes", "total_frames", "total_tasks"):
            if not isinstance(info[key], int) or info[key] < 0:
                self.fatal(
                    f"meta/info.json: {key} is {info[key]!r}, expected an int >= 0"
                )
        for key in ("chunks_size", "fps"):
            if not isinstance(info[key], int) or info[key] <= 0:
                self.error(
                    f"meta/info.json: {key} is {info[key]!r}, expected an int > 0"
                )
        for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
            if not isinstance(info[key], (int, float)) or info[key] <= 0:
                self.error(
                    f"meta/info.json: {key} is {info[key]!r}, expected a number > 0"
                )
        if info["robot_type"] is not None and not isinstance(info["robot_type"], str):
            self.error(
                f"meta/info.json: robot_type is {info['robot_type']!r}, expected str or null"
            )
        self._check_splits(info["splits"], info["total_episodes"])
        data_path = info["data_path"]
        if not isinstance(data_path, str) or not {"{chunk_index", "{file_index"} <= set(
            re.findall(r"\{\w+", data_path)
        ):
            self.fatal(
                f"meta/info.json: data_path is {data_path!r}, expected a template with "
                "{chunk_index} and {file_index}"
            )
        features = info["features"]
        if not isinstance(features, dict) or not features:
            self.fatal("meta/info.json: features must be a non-empty object")
        for name, ft in features.items():
            self._check_feature(name, ft)
        for name in DEFAULT_FEATURES:
            ft = features.get(name)
            want = DEFAULT_DTYPES.get(name, "int64")
            if ft is None:
                self.error(f"meta/info.json: required feature {name!r} missing")
            elif ft.get("dtype") != want or list(ft.get("shape", [])) != [1]:
                self.error(
                    f"meta/info.json: feature {name!r} is {ft.get('dtype')} "
                    f"{ft.get('shape')}, expected {want} [1]"
                )
        videos = [n for n, ft in features.items() if ft.get("dtype") == "video"]
        if videos and not isinstance(info["video_path"], str):
            self.error(
                f"meta/info.json: video features {videos} but video_path is null"
            )
        if not videos and info["video_path"] is not None:
            self.warn(
                "meta/info.json: video_path is set but there are no video features"
            )
        self.features = features

    def _check_splits(self, splits: Any, total: int) -> None:
        if not isinstance(splits, dict):
            self.error(f"meta/info.json: splits is {splits!r}, expected an object")
            return
        for name, span in splits.items():
            m = re.fullmatch(r"(\d+):(\d+)", str(span))
            if not m or not 0 <= int(m[1]) <= int(m[2]) <= total:
                self.error(
                    f"meta/info.json: splits[{name!r}] is {span!r}, expected 'a:b' "
                    f"with 0 <= a <= b <= total_episodes ({total})"
                )
        if splits.get("train") != f"0:{total}":
            self.warn(
                f"meta/info.json: splits.train is {splits.get('train')!r}, expected '0:{total}'"
            )

    def _check_feature(self, name: str, ft: Any) -> None:
        where = f"meta/info.json: feature {name!r}"
        if "/" in name:
            self.error(f"{where}: names must not contain '/'")
        if not isinstance(ft, dict) or not {"dtype", "shape", "names"} <= set(ft):
            self.fatal(
                f"{where}: expected an object with dtype, shape and names, got {ft!r}"
            )
        dtype, shape = ft["dtype"], ft["shape"]
        if dtype not in ARROW_TYPES and dtype not in ("image", "video"):
            self.error(f"{where}: unknown dtype {dtype!r}")
        if (
            not isinstance(shape, list)
            or not shape
            or not all(isinstance(d, int) and d > 0 for d in shape)
        ):
            self.fatal(f"{where}: shape is {shape!r}, expected a list of positive ints")
        if dtype in ("image", "video"):
            if len(shape) != 3 or shape[2] != 3:
                self.error(f"{where}: shape is {shape}, expected [height, width, 3]")
            if ft["names"] != ["height", "width", "channels"]:
                self.error(
                    f"{where}: names is {ft['names']!r}, expected ['height', 'width', 'channels']"
                )

    # -- meta/tasks.parquet ----------------------------------------------

    def check_tasks(self) -> None:
        path = self.root / "meta/tasks.parquet"
        if not path.is_file():
            self.fatal(f"{path}: missing")
        schema = pq.read_schema(path)
        pandas_meta = (schema.metadata or {}).get(b"pandas")
        if pandas_meta is None:
            self.fatal(
                "meta/tasks.parquet: no pandas schema metadata; LeRobot's "
                "pd.read_parquet() would not get the task strings as index"
            )
        index_columns = json.loads(pandas_meta).get("index_columns", [])
        if index_columns != ["__index_level_0__"]:
            self.error(
                f"meta/tasks.parquet: pandas index_columns is {index_columns}, "
                "expected ['__index_level_0__']"
            )
        if (
            "task_index" not in schema.names
            or schema.field("task_index").type != pa.int64()
        ):
            self.fatal("meta/tasks.parquet: expected an int64 column 'task_index'")
        tasks = pd.read_parquet(path)
        if not all(isinstance(t, str) for t in tasks.index):
            self.fatal(
                f"meta/tasks.parquet: index is not task strings "
                f"(first: {tasks.index[:3].tolist()!r})"
            )
        if not tasks.index.is_unique:
            self.error("meta/tasks.parquet: task strings are not unique")
        indices = sorted(int(i) for i in tasks["task_index"])
        if indices != list(range(len(tasks))):
            self.error(
                f"meta/tasks.parquet: task_index values {indices}, expected 0..{len(tasks) - 1}"
            )
        if len(tasks) != self.info["total_tasks"]:
            self.error(
                f"meta/tasks.parquet: {len(tasks)} tasks, info.json total_tasks is "
                f"{self.info['total_tasks']}"
            )
        for text in tasks.index[:3]:  # the lookup LeRobot does when recording
            _ = int(tasks.loc[text, "task_index"])
        self.tasks = tasks

    # -- meta/episodes -------------------------------------------------

    def stats_features(self) -> list[str]:
        """Features that carry statistics (LeRobot skips strings)."""
        return [n for n, ft in self.features.items() if ft["dtype"] != "string"]

    def feature_numel(self, name: str) -> int:
        ft = self.features[name]
        return 3 if ft["dtype"] in ("image", "video") else int(np.prod(ft["shape"]))

    def check_episodes(self) -> None:
        pattern = template_regex(
            "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        )
        files = []
        for p in (self.root / "meta/episodes").glob("*/*.parquet"):
            m = pattern.search(p.relative_to(self.root).as_posix())
            if not m:
                self.error(f"{p.relative_to(self.root)}: unexpected file name")
                continue
            files.append((int(m["chunk_index"]), int(m["file_index"]), p))
        if not files:
            self.fatal("meta/episodes/chunk-000/file-000.parquet: missing")
        files.sort()
        required = list(EPISODE_COLUMNS) + ["tasks"]
        for name in self.stats_features():
            required += [f"stats/{name}/{s}" for s in EPISODE_STATS]
        for name, ft in self.features.items():
            if ft["dtype"] == "video":
                required += [f"videos/{name}/chunk_index", f"videos/{name}/file_index"]
        frames, stats_tables = [], []
        for chunk, file, path in files:
            rel = path.relative_to(self.root)
            table = pq.read_table(path)
            missing = [c for c in required if c not in table.column_names]
            if missing:
                self.fatal(f"{rel}: missing columns {missing}")
            for col in EPISODE_COLUMNS:
                if table.schema.field(col).type != pa.int64():
                    self.error(
                        f"{rel}: column {col!r} is {table.schema.field(col).type}, expected int64"
                    )
            tasks_type = table.schema.field("tasks").type
            if not (
                pa.types.is_list(tasks_type) and tasks_type.value_type == pa.string()
            ):
                self.error(
                    f"{rel}: column 'tasks' is {tasks_type}, expected list<string>"
                )
            for col in table.column_names:
                if col.startswith("stats/"):
                    self._check_stats_column(rel, table, col)
            df = table.select(
                [c for c in required if not c.startswith("stats/")]
            ).to_pandas()
            bad = df[
                (df["meta/episodes/chunk_index"] != chunk)
                | (df["meta/episodes/file_index"] != file)
            ]
            if len(bad):
                self.error(
                    f"{rel}: episodes {bad['episode_index'].tolist()[:5]} give "
                    "meta/episodes/chunk_index,file_index of another file"
                )
            frames.append(df)
            stats_tables.append(
                table.select([c for c in required if c.startswith("stats/")])
            )
        eps = pd.concat(frames, ignore_index=True)
        self.episode_stats = pa.concat_tables(stats_tables)
        n = self.info["total_episodes"]
        if eps["episode_index"].tolist() != list(range(len(eps))):
            self.fatal(
                f"meta/episodes: episode_index is not 0..{len(eps) - 1} in order "
                f"(first: {eps['episode_index'].tolist()[:8]})"
            )
        if len(eps) != n:
            self.error(
                f"meta/episodes: {len(eps)} episodes, info.json total_episodes is {n}"
            )
        if self.expect_episodes is not None and len(eps) != self.expect_episodes:
            self.error(
                f"meta/episodes: {len(eps)} episodes, expected {self.expect_episodes} (--expect-episodes)"
            )
        if (eps["length"] <= 0).any():
            self.error(
                f"meta/episodes: episodes with length <= 0: {eps.index[eps['length'] <= 0].tolist()}"
            )
        span = eps["dataset_to_index"] - eps["dataset_from_index"]
        bad = eps.index[span != eps["length"]].tolist()
        if bad:
            self.error(
                f"meta/episodes: dataset_to_index - dataset_from_index != length for episodes {bad[:8]}"
            )
        starts = eps["dataset_from_index"].tolist()
        ends = eps["dataset_to_index"].tolist()
        if starts[0] != 0 or starts[1:] != ends[:-1]:
            self.error(
                "meta/episodes: [dataset_from_index, dataset_to_index) ranges are not contiguous from 0"
            )
        total = int(eps["length"].sum())
        if total != self.info["total_frames"]:
            self.error(
                f"meta/episodes: lengths sum to {total}, info.json total_frames is {self.info['total_frames']}"
            )
        known = set(self.tasks.index) if self.tasks is not None else set()
        for ep, tasks in zip(eps["episode_index"], eps["tasks"]):
            unknown = [
                t for t in (tasks if tasks is not None else []) if t not in known
            ]
            if tasks is None or len(tasks) == 0 or unknown:
                self.error(
                    f"meta/episodes: episode {ep} tasks {tasks!r} not all in meta/tasks.parquet"
                )
                break
        self.episodes = eps

    def _check_stats_column(self, rel: Path, table: pa.Table, col: str) -> None:
        parts = col.split("/")
        if len(parts) != 3 or parts[1] not in self.features:
            return
        name, stat = parts[1], parts[2]
        t = table.schema.field(col).type
        inner = t
        while pa.types.is_list(inner) or pa.types.is_fixed_size_list(inner):
            inner = inner.value_type
        if not (pa.types.is_list(t) or pa.types.is_fixed_size_list(t)) or not (
            pa.types.is_floating(inner) or pa.types.is_integer(inner)
        ):
            self.error(f"{rel}: column {col!r} is {t}, expected list<double>")
            return
        want = 1 if stat == "count" else self.feature_numel(name)
        for i, value in enumerate(table.column(col).to_pylist()):
            arr = flat_numbers(value)
            if arr is None or arr.size != want or not np.all(np.isfinite(arr)):
                self.error(
                    f"{rel}: {col}[{i}] is {value!r}, expected {want} finite numbers"
                )
                return

    # -- data/ ---------------------------------------------------------

    def check_data(self) -> None:
        pattern = template_regex(self.info["data_path"])
        files = []
        for p in sorted((self.root / "data").rglob("*.parquet")):
            m = pattern.search(p.relative_to(self.root).as_posix())
            if not m:
                self.error(
                    f"{p.relative_to(self.root)}: does not match data_path {self.info['data_path']!r}"
                )
                continue
            files.append((int(m["chunk_index"]), int(m["file_index"]), p))
        if not files:
            self.fatal(f"no data files matching {self.info['data_path']!r}")
        files.sort()
        self.data_files = files
        columns = {n: ft for n, ft in self.features.items() if ft["dtype"] != "video"}
        images = [n for n, ft in columns.items() if ft["dtype"] == "image"]
        frames = []
        file_of_row = []
        for chunk, file, path in files:
            rel = path.relative_to(self.root)
            pf = pq.ParquetFile(path)
            schema = pf.schema_arrow
            got, want = set(schema.names), set(columns)
            if got != want:
                self.fatal(
                    f"{rel}: columns differ from info.json features: missing "
                    f"{sorted(want - got)}, extra {sorted(got - want)}"
                )
            for name, ft in columns.items():
                self._check_arrow_type(rel, name, ft, schema.field(name).type)
            scalar = [n for n in columns if n not in images]
            df = pf.read(columns=scalar).to_pandas()
            self._check_layout(rel, pf, df)
            for name in images:
                self._check_images(
                    rel, name, columns[name], pf.read(columns=[name]).column(name), df
                )
            frames.append(df)
            file_of_row += [(chunk, file)] * len(df)
        data = pd.concat(frames, ignore_index=True)
        data["_file"] = file_of_row
        self.data = data
        self._check_index(data)

    def _check_arrow_type(self, rel: Path, name: str, ft: dict, t: pa.DataType) -> None:
        dtype, shape = ft["dtype"], ft["shape"]
        if dtype == "image":
            if t != IMAGE_TYPE:
                self.error(
                    f"{rel}: column {name!r} is {t}, expected {IMAGE_TYPE} (image)"
                )
            return
        base = ARROW_TYPES.get(dtype)
        if base is None:
            return
        if shape == [1]:
            if t != base:
                self.error(
                    f"{rel}: column {name!r} is {t}, expected {base} (shape [1])"
                )
        elif len(shape) == 1:
            if not (
                pa.types.is_fixed_size_list(t)
                and t.list_size == shape[0]
                and t.value_type == base
            ):
                self.error(
                    f"{rel}: column {name!r} is {t}, expected fixed_size_list<{base}>[{shape[0]}]"
                )
        else:
            self.warn(
                f"{rel}: column {name!r} has shape {shape}; arrow type {t} not checked"
            )

    def _check_layout(self, rel: Path, pf: pq.ParquetFile, df: pd.DataFrame) -> None:
        meta = pf.metadata
        groups = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
        episodes = df["episode_index"].to_numpy()
        bounds = np.flatnonzero(np.diff(episodes)) + 1
        runs = np.diff(np.r_[0, bounds, len(episodes)])
        if groups != runs.tolist():
            self.warn(
                f"{rel}: row groups {groups[:6]} are not one per episode {runs.tolist()[:6]}"
            )
        codecs = {
            meta.row_group(i).column(j).compression
            for i in range(meta.num_row_groups)
            for j in range(meta.num_columns)
        }
        if codecs != {"SNAPPY"}:
            self.warn(f"{rel}: compression {sorted(codecs)}, expected SNAPPY")

    def _check_images(
        self, rel: Path, name: str, ft: dict, column: pa.ChunkedArray, df: pd.DataFrame
    ) -> None:
        h, w, c = ft["shape"]
        col = column.combine_chunks()
        data = col.field("bytes")
        paths = col.field("path")
        if data.null_count:
            self.error(
                f"{rel}: column {name!r}: {data.null_count} rows without PNG bytes"
            )
            return
        if paths.null_count != len(paths):
            self.warn(
                f"{rel}: column {name!r}: {len(paths) - paths.null_count} rows with a non-null path"
            )
        first_of_episode = np.r_[True, np.diff(df["episode_index"].to_numpy()) != 0]
        for i, raw in enumerate(data.to_pylist()):
            where = f"{rel}: {name}[row {i}, episode {df['episode_index'].iat[i]}, frame {df['frame_index'].iat[i]}]"
            if raw[:8] != PNG_MAGIC:
                self.error(f"{where}: not PNG bytes (starts {raw[:8]!r})")
                return
            if self.quick and not first_of_episode[i]:
                continue
            try:
                img = Image.open(io.BytesIO(raw))
                img.load()
            except Exception as exc:  # noqa: BLE001 - report any decoder failure
                self.error(f"{where}: PNG does not decode ({exc})")
                return
            self.images_decoded += 1
            if img.size != (w, h) or len(img.getbands()) != c:
                self.error(
                    f"{where}: PNG is {img.size[1]}x{img.size[0]}x{len(img.getbands())} "
                    f"({img.mode}), feature shape is [{h}, {w}, {c}]"
                )
                return

    def _check_index(self, data: pd.DataFrame) -> None:
        n = len(data)
        if n != self.info["total_frames"]:
            self.error(
                f"data: {n} rows, info.json total_frames is {self.info['total_frames']}"
            )
        index = data["index"].to_numpy()
        if not np.array_equal(index, np.arange(n)):
            bad = int(np.flatnonzero(index != np.arange(n))[0])
            self.error(
                f"data: index is not contiguous 0..{n - 1} (row {bad} has index {index[bad]})"
            )
        eps = self.episodes
        fps = self.info["fps"]
        text_of = {}
        if self.tasks is not None:
            text_of = dict(zip(self.tasks["task_index"].astype(int), self.tasks.index))
        unknown = sorted(set(data["task_index"].astype(int)) - set(text_of))
        if unknown:
            self.error(
                f"data: task_index values {unknown[:8]} not in meta/tasks.parquet"
            )
        problems = 0
        for i in range(len(eps)):
            ep = int(eps["episode_index"].iat[i])
            lo, hi = int(eps["dataset_from_index"].iat[i]), int(
                eps["dataset_to_index"].iat[i]
            )
            length = int(eps["length"].iat[i])
            file = (
                int(eps["data/chunk_index"].iat[i]),
                int(eps["data/file_index"].iat[i]),
            )
            tasks = eps["tasks"].iat[i]
            part = data.iloc[lo:hi]
            msg = None
            if len(part) != length or (part["episode_index"] != ep).any():
                found = sorted(set(part["episode_index"].tolist()))[:4]
                msg = (
                    f"rows [{lo}, {hi}) hold episode_index {found}, expected only {ep}"
                )
            elif not np.array_equal(part["frame_index"].to_numpy(), np.arange(length)):
                head = part["frame_index"].tolist()[:5]
                msg = f"frame_index is not 0..{length - 1} (starts {head})"
            elif set(part["_file"]) != {file}:
                msg = f"rows are in data files {sorted(set(part['_file']))}, episode says {file}"
            else:
                ts = part["timestamp"].to_numpy(np.float64)
                steps = np.diff(ts)
                used = {text_of.get(t) for t in set(part["task_index"].astype(int))}
                if len(steps) and np.max(np.abs(steps - 1.0 / fps)) > TIMESTAMP_TOL_S:
                    msg = f"timestamps are not spaced 1/fps = {1.0 / fps:.6f} s apart"
                elif tasks is not None and used != set(tasks):
                    msg = f"tasks of its frames {sorted(map(str, used))} != episode tasks {list(tasks)}"
                else:
                    msg = self._episode_stats_problem(i, part, length)
                    if abs(ts[0]) > TIMESTAMP_TOL_S:
                        self.warn(
                            f"data: episode {ep} starts at timestamp {ts[0]}, expected 0"
                        )
            if msg:
                self.error(f"data: episode {ep}: {msg}")
                problems += 1
                if problems >= 5:
                    self.error("data: (more episode problems not listed)")
                    break

    def _episode_stats_problem(
        self, i: int, part: pd.DataFrame, length: int
    ) -> str | None:
        """Compare an episode's stats/* columns with its frames (count, min, max)."""
        st = self.episode_stats
        for name in self.stats_features():
            count = flat_numbers(st.column(f"stats/{name}/count")[i].as_py())
            if count is None or int(count[0]) != length:
                return f"stats/{name}/count is {count}, expected length {length}"
            if name not in part or self.features[name]["dtype"] in ("image", "video"):
                continue
            values = (
                np.stack(part[name].to_numpy()).astype(np.float64).reshape(length, -1)
            )
            for s, got in (("min", values.min(axis=0)), ("max", values.max(axis=0))):
                want = flat_numbers(st.column(f"stats/{name}/{s}")[i].as_py())
                if not np.allclose(want, got, rtol=1e-5, atol=1e-6):
                    return f"stats/{name}/{s} {want[:4]} != frames' {s} {got[:4]}"
        return None

    # -- meta/stats.json -------------------------------------------------

    def check_stats(self) -> None:
        path = self.root / "meta/stats.json"
        if not path.is_file():
            self.fatal(f"{path}: missing")
        stats = json.loads(path.read_text())
        total = self.info["total_frames"]
        for name in self.stats_features():
            ft = self.features[name]
            st = stats.get(name)
            if not isinstance(st, dict):
                self.error(f"meta/stats.json: no statistics for feature {name!r}")
                continue
            missing = [s for s in GLOBAL_STATS if s not in st]
            if missing:
                self.error(f"meta/stats.json: {name}: missing {missing}")
                continue
            visual = ft["dtype"] in ("image", "video")
            want_shape = (3, 1, 1) if visual else tuple(ft["shape"])
            arrays = {}
            for s in GLOBAL_STATS:
                arr = (
                    np.asarray(st[s], dtype=np.float64)
                    if flat_numbers(st[s]) is not None
                    else None
                )
                want = (1,) if s == "count" else want_shape
                if arr is None or arr.shape != want or not np.all(np.isfinite(arr)):
                    self.error(
                        f"meta/stats.json: {name}.{s} is {st[s]!r}, expected shape {list(want)} of finite numbers"
                    )
                    break
                arrays[s] = arr
            else:
                self._check_stat_values(name, arrays, visual, total)

    def _check_stat_values(
        self, name: str, a: dict[str, np.ndarray], visual: bool, total: int
    ) -> None:
        tol = 1e-6
        if int(a["count"][0]) != total:
            self.error(
                f"meta/stats.json: {name}.count is {int(a['count'][0])}, expected total_frames {total}"
            )
        order = [
            ("min", "q01"),
            ("q01", "q99"),
            ("q99", "max"),
            ("min", "mean"),
            ("mean", "max"),
        ]
        for lo, hi in order:
            if np.any(a[lo] > a[hi] + tol * (1 + np.abs(a[hi]))):
                self.error(
                    f"meta/stats.json: {name}: {lo} > {hi} ({a[lo].ravel()[:4]} vs {a[hi].ravel()[:4]})"
                )
                return
        if np.any(a["std"] < 0):
            self.error(f"meta/stats.json: {name}: negative std")
        if visual:
            if np.any(a["min"] < -tol) or np.any(a["max"] > 1 + tol):
                self.error(
                    f"meta/stats.json: {name}: image statistics must lie in [0, 1]"
                )
            return
        if self.data is None or name not in self.data:
            return
        values = np.stack(self.data[name].to_numpy()).astype(np.float64)
        values = values.reshape(len(values), -1)
        for s, got in (("min", values.min(axis=0)), ("max", values.max(axis=0))):
            if not np.allclose(a[s].ravel(), got, rtol=1e-5, atol=1e-6):
                self.error(
                    f"meta/stats.json: {name}.{s} {a[s].ravel()[:4]} != data {s} {got[:4]}"
                )

    # -- driver ----------------------------------------------------------

    def run(self) -> None:
        if not self.root.is_dir():
            self.fatal(f"{self.root}: not a directory")
        self.check_info()
        self.check_tasks()
        self.check_episodes()
        self.check_data()
        self.check_stats()

    def summary(self) -> str:
        info = self.info
        size = sum(p.stat().st_size for _, _, p in self.data_files) / 2**20
        feats = ", ".join(
            f"{n} {ft['dtype']}{ft['shape']}" for n, ft in self.features.items()
        )
        return (
            f"OK {self.root}: LeRobotDataset {info['codebase_version']}, "
            f"{info['total_episodes']} episodes, {info['total_frames']} frames, "
            f"{info['total_tasks']} tasks, {info['fps']} fps, {len(self.data_files)} data "
            f"file(s) ({size:.1f} MiB), {self.images_decoded} PNGs decoded\n"
            f"  features: {feats}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("--expect-episodes", type=int, default=None, metavar="N")
    parser.add_argument(
        "--quick", action="store_true", help="decode only each episode's first image"
    )
    parser.add_argument(
        "--strict", action="store_true", help="treat layout warnings as errors"
    )
    args = parser.parse_args(argv)
    checker = Checker(args.dataset_dir, args.expect_episodes, args.quick, args.strict)
    try:
        checker.run()
    except Fatal as exc:
        checker.errors.append(str(exc))
    for message in checker.warnings:
        print(f"warning: {message}", file=sys.stderr)
    if checker.errors:
        for message in checker.errors:
            print(f"error: {message}", file=sys.stderr)
        print(
            f"INVALID {args.dataset_dir}: {len(checker.errors)} problem(s)",
            file=sys.stderr,
        )
        return 1
    print(checker.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
