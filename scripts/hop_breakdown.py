#!/usr/bin/env python3
"""Where a dora graph's time goes, per hop, from a hop trace (UNIMPA_HOP_TRACE=DIR).

    UNIMPA_HOP_TRACE=$PWD/runs/hops unimpa eval --graph graphs/deploy/metaworld.yml ...
    python3 scripts/hop_breakdown.py runs/hops [--path node/port,...] [--json out.json]

Every Rust operator writes DIR/<node>.jsonl, one line per input it received (see
`HopTrace` in msg/src/node.rs). For each node and input port this prints the median
(and 90th percentile) of:

- transit: the sender's send to this node's receive (dora's daemon and shared-memory
  path, plus any queueing behind this node's earlier work);
- link: transit of the inputs that found this node idle (it waited in `recv` longer than
  the transit), i.e. the link alone, without queueing;
- decode, op (the operator's handler), send (dora's send_output of its answers).

`--path` names the hops of one plan step, in order (default: the UniMPA deploy graph's
plan path, broker request to the action at the sim); the path's sums split a plan step
into operator time and dataflow time (link + decode + send). The Python sim's own
receive is not traced: its hop is the one link the path does not include.
"""
import argparse
import json
import pathlib
import statistics
import sys

PLAN_PATH = "vlm-prefix/plan_request,world-expert/prefix,flow-denoiser/world,broker/action_chunk,safety/action"


def q(xs, p):
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dir")
    ap.add_argument("--path", default=PLAN_PATH)
    ap.add_argument("--json")
    a = ap.parse_args()
    files = sorted(pathlib.Path(a.dir).glob("*.jsonl"))
    if not files:
        sys.exit(f"{a.dir}: no <node>.jsonl hop traces (run the graph with UNIMPA_HOP_TRACE={a.dir})")
    rows = {}
    for f in files:
        for n, line in enumerate(f.read_text().splitlines()):
            try:
                r = json.loads(line)
            except json.JSONDecodeError as e:
                sys.exit(f"{f}:{n + 1}: {e}")
            rows.setdefault((f.stem, r["port"]), []).append(r)
    table = {}
    print("| node / input | n | transit ms (p50 / p90) | link ms (idle receiver, p50) | decode ms | op ms | send ms |")
    print("|---|---|---|---|---|---|---|")
    for (node, port), rs in sorted(rows.items()):
        col = lambda k: [r[k] / 1e3 for r in rs]
        link = [r["transit_us"] / 1e3 for r in rs if r["wait_us"] > r["transit_us"]]
        t = {
            "n": len(rs),
            "transit_p50": statistics.median(col("transit_us")),
            "transit_p90": q(col("transit_us"), 0.9),
            "link_p50": statistics.median(link) if link else float("nan"),
            "link_n": len(link),
            "decode_p50": statistics.median(col("decode_us")),
            "op_p50": statistics.median(col("op_us")),
            "send_p50": statistics.median(col("send_us")),
        }
        table[f"{node}/{port}"] = t
        print(
            f"| {node} / {port} | {t['n']} | {t['transit_p50']:.2f} / {t['transit_p90']:.2f} | "
            f"{t['link_p50']:.2f} ({t['link_n']}) | {t['decode_p50']:.3f} | {t['op_p50']:.2f} | {t['send_p50']:.3f} |"
        )
    hops = [h for h in a.path.split(",") if h]
    missing = [h for h in hops if h not in table]
    summary = {"hops": table}
    if missing:
        print(f"\nplan path: no trace for {', '.join(missing)} (not in this graph?)")
    else:
        link = lambda t: t["link_p50"] if t["link_n"] else t["transit_p50"]
        flow = sum(link(table[h]) + table[h]["decode_p50"] + table[h]["send_p50"] for h in hops)
        ops = sum(table[h]["op_p50"] for h in hops)
        print(f"\nplan path ({' -> '.join(hops)}), sums of medians:")
        print(f"  operators {ops:.2f} ms, dataflow (link + decode + send) {flow:.2f} ms, "
              f"dataflow share {100 * flow / max(ops + flow, 1e-9):.1f}%")
        summary["plan_path"] = {"hops": hops, "operators_ms": ops, "dataflow_ms": flow}
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
