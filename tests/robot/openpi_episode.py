"""A robot process that knows nothing of dora: it steps Meta-World itself and
asks the policy for action chunks through the real `openpi-client`
(`WebsocketClientPolicy`), executing REPLAN actions of each chunk as openpi's
LIBERO example does. Prints one JSON line: success, steps, infer times.

    python tests/robot/openpi_episode.py --port 8000 --task button-press-topdown --seed 1
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from openpi_client import websocket_client_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "nodes" / "metaworld-sim"))
import metaworld_sim as ms  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--task", default="button-press-topdown")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--replan", type=int, default=5)
    a = ap.parse_args()
    cfg = ms.SimConfig.from_env(
        {"TASKS": a.task, "EPISODES_PER_TASK": str(a.episode + 1), "SEED": str(a.seed), "MAX_STEPS": str(a.max_steps), "IMAGE_SIZE": "128"}
    )
    sim = ms.MetaWorldSim(cfg)
    sim.reset(a.episode)
    t0 = time.monotonic()
    client = websocket_client_policy.WebsocketClientPolicy(host=a.host, port=a.port)
    meta = client.get_server_metadata()
    infer_ms, round_ms = [], []
    ended = False
    while not ended:
        o = sim.observation()
        obs = {
            "observation/image": o["image_corner4"],
            "observation/wrist_image": o["image_gripper"],
            "observation/state": o["state"],
            "prompt": ms.INSTRUCTIONS[a.task],
        }
        t = time.monotonic()
        out = client.infer(obs)
        round_ms.append(1e3 * (time.monotonic() - t))
        infer_ms.append(float(out["server_timing"]["infer_ms"]))
        chunk = np.asarray(out["actions"], np.float32)
        assert chunk.ndim == 2 and chunk.shape[1] == 4 and np.isfinite(chunk).all(), chunk.shape
        for action in chunk[: a.replan]:
            r = sim.step(action)
            if r.ended:
                ended = True
                break
    print(
        json.dumps(
            {
                "success": bool(sim.succeeded),
                "steps": int(sim.t),
                "plans": len(infer_ms),
                "server_infer_ms_mean": float(np.mean(infer_ms)),
                "round_trip_ms_mean": float(np.mean(round_ms)),
                "metadata": meta,
                "wall_s": time.monotonic() - t0,
            }
        )
    )
    sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
