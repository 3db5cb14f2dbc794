"""Picture grid of the perturbation suite: the first frame of one episode,
clean and under each perturbation at the default strength, both cameras
(rows: corner4, gripperPOV; columns: clean, camera, lighting, background,
noise, robot). Also prints each kind's mean absolute pixel change and the
paraphrased instruction.

    MUJOCO_GL=egl python nodes/metaworld-sim/perturb_grid.py --task pick-place --out docs/figures/perturbations.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import metaworld_sim as ms  # noqa: E402

COLUMNS = ("clean", "camera", "lighting", "background", "noise", "robot")


def first_frame(task: str, kinds: str, size: int, episode: int, strength: float):
    env = {"TASKS": task, "EPISODES_PER_TASK": str(episode + 1), "IMAGE_SIZE": str(size),
           "SEED": "1", "PERTURB": kinds, "PERTURB_STRENGTH": str(strength)}
    sim = ms.MetaWorldSim(ms.SimConfig.from_env(env))
    try:
        sim.reset(episode)
        obs = sim.observation()
        return obs["image_corner4"], obs["image_gripper"], sim.instruction()
    finally:
        sim.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--strength", type=float, default=1.0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    from PIL import Image

    ms.configure_gl(ms.SimConfig())
    frames = {k: first_frame(a.task, "" if k == "clean" else k, a.size, a.episode, a.strength) for k in COLUMNS}
    gap = 4
    w = len(COLUMNS) * a.size + (len(COLUMNS) - 1) * gap
    grid = np.full((2 * a.size + gap, w, 3), 255, np.uint8)
    for c, k in enumerate(COLUMNS):
        for r in range(2):
            y, x = r * (a.size + gap), c * (a.size + gap)
            grid[y : y + a.size, x : x + a.size] = frames[k][r]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).save(a.out)
    clean = frames["clean"]
    for k in COLUMNS[1:]:
        d = [float(np.mean(np.abs(frames[k][r].astype(np.float32) - clean[r].astype(np.float32)))) for r in range(2)]
        print(f"{k:<11} mean |change| corner4 {d[0]:5.1f}  gripper {d[1]:5.1f} (of 255)")
    _, _, para = first_frame(a.task, "language", 16, a.episode, a.strength)
    print(f"language    '{clean[2]}' -> '{para}'")
    print(f"wrote {a.out} (columns: {', '.join(COLUMNS)}; rows: corner4, gripperPOV)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
