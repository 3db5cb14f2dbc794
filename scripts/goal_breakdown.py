#!/usr/bin/env python3
"""Success by where the goal was: rebuilds each episode's initial state of an
`unimpa eval --json` result (the sim is reseeded per episode, so no rendering or
policy is needed) and splits each task's episodes into thirds by the goal's
height (z) and by its distance from the hand at reset.

  python3 scripts/goal_breakdown.py EVAL.json [--task reach] [--data DATASET] [--out TABLE.md]

Prints one table per task: the third, its goal range, episodes, success and the
median distance the failures ended at (the sim's `final_distance`). With --data (the
training dataset) a third split: the goal's distance to the nearest goal among that
task's demonstrations (how well the demonstrations cover it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "nodes" / "metaworld-sim"))


def initial_states(result: dict) -> dict[int, list[float]]:
    """Global episode index -> the 39-value observation at reset."""
    import metaworld_sim as ms

    rows = result["episodes"]
    order = sorted({(r["task_index"], r["task"]) for r in rows})
    env = {
        "TASKS": ",".join(t for _, t in order),
        "EPISODES_PER_TASK": str(result["episodes_per_task"]),
        "SEED": str(result["seed"]),
        "RENDER": "0",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    sim = ms.MetaWorldSim(ms.SimConfig.from_env(env))
    out = {}
    for r in rows:
        obs = sim.reset(r["episode"])
        if sim.seed != r["seed"]:
            raise SystemExit(f"episode {r['episode']}: seed {sim.seed}, the result says {r['seed']}")
        out[r["episode"]] = [float(x) for x in obs]
    sim.close()
    return out


def thirds(rows: list[dict], key) -> list[list[dict]]:
    rows = sorted(rows, key=key)
    n = len(rows)
    return [rows[i * n // 3 : (i + 1) * n // 3] for i in range(3)]


def demo_goals(data: Path) -> dict[str, list[list[float]]]:
    """task -> the goal (observation.environment_state[36:39]) at frame 0 of each demonstration."""
    import metaworld_sim as ms
    import pyarrow.parquet as pq

    try:
        tasks = pq.read_table(data / "meta" / "tasks.parquet").to_pydict()
    except OSError as exc:
        raise SystemExit(f"--data {data}: no readable meta/tasks.parquet ({exc})")
    by_text = {text: name for name, text in ms.INSTRUCTIONS.items()}
    texts = tasks.get("__index_level_0__") or tasks.get("task") or []
    names = {int(i): by_text.get(t, t) for i, t in zip(tasks["task_index"], texts)}
    files = sorted((data / "data").glob("*/*.parquet"))
    if not files:
        raise SystemExit(f"--data {data}: no parquet files under data/ (a LeRobot dataset from `unimpa data generate`)")
    goals: dict[str, list[list[float]]] = {}
    for f in files:
        cols = pq.read_table(f, columns=["observation.environment_state", "frame_index", "task_index"]).to_pydict()
        for state, frame, task in zip(cols["observation.environment_state"], cols["frame_index"], cols["task_index"]):
            if frame == 0:
                goals.setdefault(names.get(int(task), str(task)), []).append([float(x) for x in state[36:39]])
    return goals


def dist(a, b) -> float:
    return sum((x - y) ** 2 for x, y in zip(a, b)) ** 0.5


def table(task: str, rows: list[dict], obs: dict[int, list[float]], demos: list[list[float]] | None = None) -> str:
    goal_z = lambda r: obs[r["episode"]][38]
    reach = lambda r: dist(obs[r["episode"]][36:39], obs[r["episode"]][0:3])
    cover = lambda r: min(dist(obs[r["episode"]][36:39], g) for g in demos)
    lines = [f"### {task} ({len(rows)} episodes)", "",
             "| split | goal range | episodes | success | failures end at (median) |", "|---|---|---:|---:|---:|"]
    splits = [("goal height z", goal_z, "m"), ("goal distance from the hand", reach, "m")]
    if demos:
        splits.append(("goal distance to the nearest demonstration's goal", cover, "m"))
    for name, key, unit in splits:
        values = [key(r) for r in rows]
        if max(values) - min(values) < 1e-3:  # e.g. push's goal is always on the table
            continue
        for i, part in enumerate(thirds(rows, key)):
            if not part:
                continue
            lo, hi = key(part[0]), key(part[-1])
            ok = sum(r["success"] for r in part)
            miss = [r["final_distance"] for r in part if not r["success"] and "final_distance" in r]
            end = f"{100 * statistics.median(miss):.1f} cm" if miss else "-"
            label = ("lowest", "middle", "highest")[i] if key is goal_z else ("nearest", "middle", "farthest")[i]
            lines.append(f"| {name}: {label} third | {lo:.3f}-{hi:.3f} {unit} | {len(part)} | "
                         f"{100 * ok / len(part):.0f}% | {end} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("result", type=Path)
    ap.add_argument("--task", action="append", help="only these tasks (repeatable)")
    ap.add_argument("--data", type=Path, help="the training dataset: adds the demonstrations' coverage split")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    try:
        result = json.loads(a.result.read_text())
        rows = result["episodes"]
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"{a.result}: not an `unimpa eval --json` result ({exc})")
    obs = initial_states(result)
    goals = demo_goals(a.data) if a.data else {}
    tasks = sorted({r["task"] for r in rows})
    text = "".join(table(t, [r for r in rows if r["task"] == t], obs, goals.get(t)) + "\n"
                   for t in tasks if not a.task or t in a.task)
    print(text, end="")
    if a.out:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
