"""rerun-view: what it logs, that bad input is dropped, and the deploy graph's
recording read back with the Rerun SDK (entity paths and frame counts)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

sys.path.insert(0, str(Path(__file__).parent))
import rerun_view as rv  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def rows(rrd: Path, entity: str) -> int:
    rec = rr.dataframe.load_recording(str(rrd))
    return rec.view(index="step", contents=entity).select().read_all().num_rows


def entities(rrd: Path) -> set:
    rec = rr.dataframe.load_recording(str(rrd))
    return {c.entity_path for c in rec.schema().component_columns()}


def test_inputs_become_images_text_and_series_on_the_step_timeline(tmp_path):
    rrd = tmp_path / "v.rrd"
    view = rv.RerunView(rr, str(rrd), "test")
    img = np.arange(4 * 6 * 3, dtype=np.uint8)
    for step in range(3):
        meta = {"episode": 0, "step": step, "encoding": "rgb8", "width": 6, "height": 4}
        view.on_input("image_corner4", pa.array(img), meta)
        view.on_input("series_action", pa.array(np.array([0.1, -0.2, 0.3, step], np.float32)), {"episode": 0, "step": step})
    view.on_input("text_plan", pa.array(["plan"]), {"episode": 0, "step": 0})
    # Bad input: refused with what was wrong, nothing logged for it.
    with pytest.raises(rv.BadInput, match="expected 4x6x3 uint8"):
        view.on_input("image_corner4", pa.array(img[:-1]), {"step": 3, "encoding": "rgb8", "width": 6, "height": 4})
    with pytest.raises(rv.BadInput, match="non-finite"):
        view.on_input("series_action", pa.array([np.nan], pa.float32()), {"step": 3})
    with pytest.raises(rv.BadInput, match="image, text or series"):
        view.on_input("state", pa.array([1.0]), {})
    assert view.logged == 7
    rr.disconnect()
    assert {"/image_corner4", "/series_action/0", "/series_action/3", "/text_plan"} <= entities(rrd)
    assert rows(rrd, "/image_corner4") == 3
    assert rows(rrd, "/series_action/3") == 3
    rec = rr.dataframe.load_recording(str(rrd))
    t = rec.view(index="step", contents="/series_action/3").select().read_all()
    col = [c for c in t.column_names if c.startswith("/series_action/3")][0]
    assert [v[0] for v in t.column(col).to_pylist()] == [0.0, 1.0, 2.0]


def test_the_deploy_graph_records_every_step_and_plan(tmp_path):
    """One 12-step episode of graphs/deploy/metaworld-rerun.yml with RRD set (what CI runs)."""
    unimpa = ROOT / "target/debug/unimpa"
    assert unimpa.exists(), "build first: cargo build --workspace"
    rrd = tmp_path / "run.rrd"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run(
        [str(unimpa), "eval", "--graph", "graphs/deploy/metaworld-rerun.yml", "--checkpoint",
         "checkpoints/unimpa-small-pix", "--tasks", "reach", "--episodes", "1", "--max-steps", "12",
         "--set", f"RRD={rrd}"],
        cwd=ROOT, env=env, check=True, capture_output=True, timeout=600,
    )
    want = {"/image_corner4", "/image_gripper", "/text_instruction", "/text_plan"}
    want |= {f"/series_action/{i}" for i in range(4)} | {f"/series_chunk/{i}" for i in range(40)}
    assert want <= entities(rrd)
    # 12 control steps: one frame of each camera and one executed action per step;
    # a plan every 5 steps (REPLAN_STEPS 5): steps 0, 5 and 10.
    assert rows(rrd, "/image_corner4") == 12
    assert rows(rrd, "/image_gripper") == 12
    assert rows(rrd, "/series_action/0") == 12
    assert rows(rrd, "/series_chunk/0") == 3
    assert rows(rrd, "/text_plan") == 3
