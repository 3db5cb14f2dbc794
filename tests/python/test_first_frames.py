"""scripts/first_frames.py on a made-up two-camera dataset: one column per episode's
first frame, one row per camera, pixels where they belong; a path without
meta/info.json is refused with the fix."""
import io
import json
import pathlib
import subprocess
import sys

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "first_frames.py"


def png(colour):
    b = io.BytesIO()
    Image.new("RGB", (4, 3), colour).save(b, format="PNG")
    return {"bytes": b.getvalue(), "path": None}


def dataset(root):
    (root / "meta").mkdir(parents=True)
    feats = {"observation.images.a": {"dtype": "image"}, "observation.images.b": {"dtype": "image"},
             "action": {"dtype": "float32"}}
    (root / "meta" / "info.json").write_text(json.dumps({"features": feats}))
    # episode 0: frames 0, 1; episode 1: frame 0; episode 2: frame 0 (in a second file)
    rows = [(0, 0, (10, 0, 0), (0, 10, 0)), (0, 1, (99, 99, 99), (99, 99, 99)), (1, 0, (20, 0, 0), (0, 20, 0))]
    d = root / "data" / "chunk-000"
    d.mkdir(parents=True)
    for name, part in [("file-000.parquet", rows), ("file-001.parquet", [(2, 0, (30, 0, 0), (0, 30, 0))])]:
        pq.write_table(pa.table({
            "observation.images.a": [png(r[2]) for r in part], "observation.images.b": [png(r[3]) for r in part],
            "episode_index": [r[0] for r in part], "frame_index": [r[1] for r in part]}), d / name)


def test_one_column_per_episode_one_row_per_camera(tmp_path):
    dataset(tmp_path / "ds")
    out = tmp_path / "f.png"
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "ds"), "--out", str(out), "--episodes", "3",
                        "--scale", "1"], capture_output=True, text=True, check=True)
    assert "episodes [0, 1, 2]" in r.stdout
    im = Image.open(out).convert("RGB")
    assert im.size == (12, 6)
    # row 0 = camera a (red 10/20/30), row 1 = camera b (green); frame 1 of episode 0 is never used
    assert [im.getpixel((x, 1)) for x in (1, 5, 9)] == [(10, 0, 0), (20, 0, 0), (30, 0, 0)]
    assert [im.getpixel((x, 4)) for x in (1, 5, 9)] == [(0, 10, 0), (0, 20, 0), (0, 30, 0)]


def test_fewer_episodes_stop_early_and_scale_doubles(tmp_path):
    dataset(tmp_path / "ds")
    out = tmp_path / "f.png"
    subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "ds"), "--out", str(out), "--episodes", "2"],
                   capture_output=True, text=True, check=True)
    assert Image.open(out).size == (16, 12)


def test_a_directory_without_info_is_refused_with_the_fix(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--out", str(tmp_path / "f.png")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "meta/info.json" in r.stderr
