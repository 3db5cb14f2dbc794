#!/usr/bin/env python3
"""Success by where the goal was: rebuilds each episode's initial state of an
`unimpa eval --json` result (the sim is reseeded per episode, so no rendering or
policy is needed) and splits each task's episodes into thirds by the goal's
height (z) and by its distance from the hand at reset.

  python3 scripts/goal_breakdown.py EVAL.json [--task reach] [--out TABLE.md]

Prints one table per task: the third, its goal range, episodes, success and the
median distance the failures ended at (the sim's `final_distance`).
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


def table(task: str, rows: list[dict], obs: dict[int, list[float]]) -> str:
    goal_z = lambda r: obs[r["episode"]][38]
    reach = lambda r: sum((a - b) ** 2 for a, b in zip(obs[r["episode"]][36:39], obs[r["episode"]][0:3])) ** 0.5
    lines = [f"### {task} ({len(rows)} episodes)", "",
             "| split | goal range | episodes | success | failures end at (median) |", "|---|---|---:|---:|---:|"]
    for name, key, unit in (("goal height z", goal_z, "m"), ("goal distance from the hand", reach, "m")):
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
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    try:
        result = json.loads(a.result.read_text())
        rows = result["episodes"]
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"{a.result}: not an `unimpa eval --json` result ({exc})")
    obs = initial_states(result)
    tasks = sorted({r["task"] for r in rows})
    text = "".join(table(t, [r for r in rows if r["task"] == t], obs) + "\n"
                   for t in tasks if not a.task or t in a.task)
    print(text, end="")
    if a.out:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
