"""Load test of the openpi server on loopback (issue J): CLIENTS concurrent
clients, each making REQUESTS answered requests as episodes of EPISODE
requests (one connection per episode, as an openpi robot loop does). One client
drives at a time, so the others' requests are refused until the driver's
episode ends; a refused client retries after 2 ms. Bounded: it stops after the
requests are answered or after --max-seconds.

The server runs in its own process (the real websocket server and request
validation, a zero policy: ``answer_locally``), so its RSS is measured alone.

    python nodes/openpi-server/loadtest.py [--clients 4 --requests 500 --json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import openpi_server as srv  # noqa: E402


def serve(stats: str, port_file: str) -> None:
    cfg = srv.ServerConfig.from_env({"STATS": stats, "PORT": "0", "CHUNK": "10", "IMAGE_SIZE": "128", "MAX_CLIENTS": "8"})
    s = srv.Server(cfg)
    s.start()
    Path(port_file).write_text(str(s.port))
    stop = threading.Event()
    srv.answer_locally(s, lambda msgs: np.zeros(cfg.chunk * cfg.action_dim, np.float32), stop)


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=500, help="answered requests per client")
    ap.add_argument("--episode", type=int, default=50, help="requests per connection")
    ap.add_argument("--max-seconds", type=float, default=300.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--serve", nargs=2, metavar=("STATS", "PORT_FILE"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve:
        serve(*a.serve)
        return 0
    from websockets.sync.client import connect

    tmp = Path(tempfile.mkdtemp())
    stats = tmp / "stats.json"
    stats.write_text(json.dumps({"action": {"mean": [0.0] * 4, "std": [1.0] * 4}}))
    port_file = tmp / "port"
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(stats), str(port_file)])
    try:
        t0 = time.monotonic()
        while not port_file.exists() or not port_file.read_text():
            if time.monotonic() - t0 > 30 or proc.poll() is not None:
                print("the server did not start", file=sys.stderr)
                return 1
            time.sleep(0.05)
        uri = f"ws://127.0.0.1:{port_file.read_text()}"
        rng = np.random.default_rng(0)
        obs = {
            "observation/image": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
            "observation/state": np.zeros(4, np.float32),
            "prompt": "push the puck to the goal",
        }
        frame = srv.packb(obs)
        # Warm-up (imports, first resize), then the RSS before.
        ws = connect(uri, compression=None, max_size=None)
        ws.recv()
        for _ in range(20):
            ws.send(frame)
            ws.recv()
        ws.close()
        time.sleep(0.3)
        rss_before = rss_kib(proc.pid)
        deadline = time.monotonic() + a.max_seconds
        lat: list[float] = []
        refused = [0] * a.clients
        errors: list[str] = []
        lock = threading.Lock()

        def client(i: int) -> None:
            done = 0
            while done < a.requests and time.monotonic() < deadline:
                ws = connect(uri, compression=None, max_size=None)
                ws.recv()
                n = 0
                while n < a.episode and done < a.requests and time.monotonic() < deadline:
                    t = time.perf_counter()
                    ws.send(frame)
                    r = ws.recv(timeout=30)
                    dt = time.perf_counter() - t
                    if isinstance(r, bytes):
                        acts = srv.unpackb(r)["actions"]
                        if acts.shape != (10, 4) or not np.isfinite(acts).all():
                            with lock:
                                errors.append(f"client {i}: bad actions {acts.shape}")
                        with lock:
                            lat.append(dt)
                        n, done = n + 1, done + 1
                    elif "is driving the robot" in r:
                        refused[i] += 1
                        time.sleep(0.002)
                    else:
                        with lock:
                            errors.append(f"client {i}: {r}")
                        return
                ws.close()

        t_start = time.monotonic()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(a.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.monotonic() - t_start
        time.sleep(0.3)
        rss_after = rss_kib(proc.pid)
        ms = np.asarray(lat) * 1e3
        out = {
            "clients": a.clients,
            "requests_per_client": a.requests,
            "answered": len(lat),
            "expected": a.clients * a.requests,
            "refused_busy": sum(refused),
            "errors": errors,
            "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
            "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
            "wall_s": wall,
            "server_rss_kib_before": rss_before,
            "server_rss_kib_after": rss_after,
            "server_alive": proc.poll() is None,
        }
        print(json.dumps(out, indent=1))
        if a.json:
            a.json.write_text(json.dumps(out, indent=1))
        ok = out["answered"] == out["expected"] and not errors and out["server_alive"]
        return 0 if ok else 1
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
