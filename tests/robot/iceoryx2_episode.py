"""A robot process that knows nothing of dora: it steps Meta-World itself and
talks to the policy graph only through iceoryx2 shared memory
(`graphs/deploy/iceoryx2.yml`, services `{service}/observation` and
`{service}/action`). Each control step it writes both camera frames and the
state into a loaned sample, waits for the envelope's command for that step
and applies it. Prints one JSON line: success, steps, round-trip times.

    python tests/robot/iceoryx2_episode.py --service unimpa --task button-press-topdown --seed 1
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "nodes" / "metaworld-sim"))
sys.path.insert(0, str(ROOT / "operators" / "iceoryx2-bridge" / "python"))
import metaworld_sim as ms  # noqa: E402
import unimpa_iceoryx2 as link  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--service", default="unimpa")
    ap.add_argument("--task", default="button-press-topdown")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--layout", help="JSON of `iceoryx2-bridge --layout`, checked before connecting")
    a = ap.parse_args()
    if a.layout:
        link.check_layout(json.loads(Path(a.layout).read_text()))
    cfg = ms.SimConfig.from_env(
        {"TASKS": a.task, "EPISODES_PER_TASK": str(a.episode + 1), "SEED": str(a.seed), "MAX_STEPS": str(a.max_steps), "IMAGE_SIZE": "128"}
    )
    sim = ms.MetaWorldSim(cfg)
    sim.reset(a.episode)
    policy = link.PolicyLink(a.service)
    t0 = time.monotonic()
    policy.wait_for_policy()
    wait_s = time.monotonic() - t0
    round_ms, holds, max_abs = [], 0, 0.0
    instruction = ms.INSTRUCTIONS[a.task]
    while True:
        o = sim.observation()
        step = int(sim.t)
        t = time.monotonic()
        policy.send_step(a.episode, step, [o["image_corner4"], o["image_gripper"]], o["state"], instruction)
        cmd = policy.wait_command(a.episode, step)
        round_ms.append(1e3 * (time.monotonic() - t))
        holds += int(cmd.hold)
        assert cmd.action.shape == (4,) and np.isfinite(cmd.action).all(), cmd
        max_abs = max(max_abs, float(np.abs(cmd.action).max()))
        if sim.step(cmd.action).ended:
            break
    policy.send_done(a.episode, int(sim.t), bool(sim.succeeded))
    policy.send_end()
    print(
        json.dumps(
            {
                "success": bool(sim.succeeded),
                "steps": int(sim.t),
                "holds": holds,
                "max_abs_action": max_abs,
                "round_trip_ms_mean": float(np.mean(round_ms)),
                "round_trip_ms_p50": float(np.median(round_ms)),
                "wait_for_policy_s": wait_s,
                "wall_s": time.monotonic() - t0,
            }
        )
    )
    policy.close()
    sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
