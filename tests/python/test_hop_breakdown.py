"""scripts/hop_breakdown.py on a made-up trace: medians per node/port, the link column
only from inputs that found their node idle, and the plan path's split."""
import json
import pathlib
import subprocess
import sys

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "hop_breakdown.py"


def line(port, transit, wait, decode=10.0, op=100.0, send=5.0):
    return json.dumps({"t": 0.0, "port": port, "episode": 0, "step": 0, "transit_us": transit, "wait_us": wait,
                       "decode_us": decode, "op_us": op, "send_us": send, "outputs": 1})


def test_medians_link_and_plan_path(tmp_path):
    # a/x: three inputs, the one at 9000 us came while the node was busy (wait 0): queueing.
    (tmp_path / "a.jsonl").write_text("\n".join([line("x", 1000, 5000), line("x", 3000, 5000), line("x", 9000, 0)]) + "\n")
    (tmp_path / "b.jsonl").write_text(line("y", 2000, 9000, op=4000, send=1000) + "\n")
    out = tmp_path / "s.json"
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--path", "a/x,b/y", "--json", str(out)],
                       capture_output=True, text=True, check=True)
    s = json.loads(out.read_text())
    a, b = s["hops"]["a/x"], s["hops"]["b/y"]
    assert (a["n"], a["transit_p50"], a["link_p50"], a["link_n"]) == (3, 3.0, 2.0, 2)
    assert (b["op_p50"], b["send_p50"]) == (4.0, 1.0)
    # dataflow = link + decode + send of both hops; operators = the handlers.
    assert abs(s["plan_path"]["dataflow_ms"] - (2.0 + 0.01 + 0.005 + 2.0 + 0.01 + 1.0)) < 1e-9
    assert abs(s["plan_path"]["operators_ms"] - 4.1) < 1e-9
    assert "| a / x | 3 |" in r.stdout


def test_an_empty_directory_is_refused_with_the_fix(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode != 0 and "UNIMPA_HOP_TRACE" in r.stderr
