#!/usr/bin/env python3
"""faiss IndexFlatIP on the banks `unimpa bench retrieval --dump DIR` wrote,
one query at a time (as the policy retrieves) and as one batch, next to our
numbers from the same run. Needs numpy, safetensors and faiss-cpu (PyPI), not
a dependency of unimpa:

    ./target/debug/unimpa bench retrieval --entries 100000,1000000 --dump /tmp/rbench
    python scripts/bench_retrieval_faiss.py /tmp/rbench
"""

import glob
import json
import os
import sys
import time

import faiss
from safetensors.numpy import load_file


def main(d: str) -> None:
    print(f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads")
    print(f"  {'entries':>9} {'faiss 1-query ms':>17} {'faiss batch ms/q':>17} {'ours nearest ms':>16} {'ours c2f ms':>12} {'faiss/ours':>11} {'ours batch ms/q':>16} {'batch faiss/ours':>17} {'top-1 agree':>12}")
    for path in sorted(glob.glob(os.path.join(d, "bank_*.safetensors")), key=lambda p: int(p.split("_")[-1].split(".")[0])):
        m = int(path.split("_")[-1].split(".")[0])
        t = load_file(path)
        keys, queries, ours_top1 = t["keys"], t["queries"], t["ours_top1"]
        qn = queries / ((queries**2).sum(1, keepdims=True) ** 0.5)
        index = faiss.IndexFlatIP(keys.shape[1])
        index.add(keys)
        index.search(qn[:1], 1)  # warm-up
        t0 = time.perf_counter()
        top = []
        for q in qn:
            _, i = index.search(q[None], 1)
            top.append(int(i[0, 0]))
        single = (time.perf_counter() - t0) * 1000 / len(qn)
        times = []
        for _ in range(3):  # the median of 3 batches, as `unimpa bench retrieval` times its own
            t0 = time.perf_counter()
            index.search(qn, 1)
            times.append((time.perf_counter() - t0) * 1000 / len(qn))
        batch = sorted(times)[1]
        ours = json.load(open(os.path.join(d, f"ours_{m}.json")))
        nearest, c2f = ours["nearest"]["ms_per_query"], ours["coarse-to-fine (32)"]["ms_per_query"]
        ours_batch = ours.get("batched", {}).get("ms_per_query", float("nan"))
        agree = sum(int(a == b) for a, b in zip(top, ours_top1)) / len(top)
        print(f"  {m:>9} {single:>17.3f} {batch:>17.3f} {nearest:>16.3f} {c2f:>12.3f} {single / c2f:>10.2f}x {ours_batch:>16.3f} {batch / ours_batch:>16.2f}x {agree:>11.0%}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "/tmp/rbench")
