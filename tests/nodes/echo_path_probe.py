#!/usr/bin/env python3
"""Probe node: records how dora started it (argv, cwd, interpreter, env).

Writes a JSON line to $PROBE_OUT (appending) and exits; used to find out how
`dora run` resolves a node's `path:` and passes `env:` values.
"""

from __future__ import annotations

import json
import os
import sys

record = {
    "node_id": os.environ.get("PROBE_NAME", "?"),
    "argv0": sys.argv[0],
    "file": os.path.abspath(__file__),
    "cwd": os.getcwd(),
    "executable": sys.executable,
    "env": {
        k: os.environ[k]
        for k in ("PROBE_INT", "PROBE_BOOL", "PROBE_FLOAT", "PROBE_STR")
        if k in os.environ
    },
    "dora_vars": sorted(k for k in os.environ if k.startswith("DORA")),
}
out = os.environ.get("PROBE_OUT")
if out:
    with open(out, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
print(json.dumps(record), file=sys.stderr)
