"""Tests of the Meta-World simulator node without dora (about 15 s on 2 cores).

Run: pytest nodes/metaworld-sim/test_metaworld_sim.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "metaworld-expert"))

import metaworld_sim as ms  # noqa: E402

# Pick the GL backend before anything imports mujoco (it binds at import time).
ms.configure_gl(ms.SimConfig())
pytestmark = pytest.mark.filterwarnings("ignore:Constant.*may be too high")

OBS_PORTS = ["image_corner4", "image_gripper", "state", "obs_full"]
BASE_ENV = {"TASKS": "reach,push", "EPISODES_PER_TASK": "2", "IMAGE_SIZE": "64"}


# -- configuration ---------------------------------------------------------


def test_config_defaults():
    cfg = ms.SimConfig.from_env({})
    assert cfg.tasks == (
        "reach",
        "push",
        "pick-place",
        "drawer-open",
        "button-press-topdown",
    )
    assert (cfg.episodes_per_task, cfg.seed, cfg.max_steps, cfg.image_size) == (
        10,
        0,
        200,
        128,
    )
    assert cfg.stop_on_success and cfg.render and cfg.results == ""
    assert cfg.mujoco_gl == "egl"
    assert cfg.num_episodes == 50


def test_config_shards_split_the_episodes():
    env = {"TASKS": "reach,push", "EPISODES_PER_TASK": "3"}
    assert ms.SimConfig.from_env(env).shard_episodes == [0, 1, 2, 3, 4, 5]
    shards = [ms.SimConfig.from_env({**env, "SHARD": f"{i}/4"}) for i in range(4)]
    assert [c.shard_episodes for c in shards] == [[0, 4], [1, 5], [2], [3]]
    # Seeds and tasks are those of the whole run, whichever shard runs the episode.
    assert shards[1].episode_seed(5) == ms.SimConfig.from_env(env).episode_seed(5)
    assert shards[1].episode_task(5) == (1, "push")
    for bad, msg in [("2/2", "expected i/n"), ("x", "expected i/n"), ("0/0", "expected i/n"),
                     ("6/7", "has no episode")]:
        with pytest.raises(ms.ConfigError, match=msg):
            ms.SimConfig.from_env({**env, "SHARD": bad})


def test_config_seeds_and_tasks():
    cfg = ms.SimConfig.from_env(
        {"TASKS": " reach , push ", "EPISODES_PER_TASK": "3", "SEED": "2"}
    )
    assert cfg.tasks == ("reach", "push")
    assert cfg.episode_task(2) == (0, "reach") and cfg.episode_task(3) == (1, "push")
    assert cfg.episode_seed(4) == 200_004


@pytest.mark.parametrize(
    "env, message",
    [
        ({"TASKS": "reach,fly"}, "TASKS='reach,fly': unknown task 'fly'"),
        ({"TASKS": "reach-v3"}, "drop the -v3 suffix"),
        ({"TASKS": "reach,reach"}, "at most once"),
        ({"EPISODES_PER_TASK": "0"}, "EPISODES_PER_TASK='0': expected an integer >= 1"),
        ({"EPISODES_PER_TASK": "ten"}, "EPISODES_PER_TASK='ten': expected an integer"),
        ({"SEED": "-1"}, "SEED='-1': expected an integer in [0, "),
        ({"MAX_STEPS": "501"}, "MAX_STEPS='501': expected an integer in [1, 500]"),
        (
            {"IMAGE_SIZE": "12.5"},
            "IMAGE_SIZE='12.5': expected an integer in [16, 1024]",
        ),
        ({"STOP_ON_SUCCESS": "yes"}, "STOP_ON_SUCCESS='yes': expected 0 or 1"),
        ({"RENDER": "2"}, "RENDER='2': expected 0 or 1"),
        ({"MUJOCO_GL": "vulkan"}, "MUJOCO_GL='vulkan': expected one of egl, osmesa"),
    ],
)
def test_config_errors(env, message):
    with pytest.raises(ms.ConfigError) as info:
        ms.SimConfig.from_env(env)
    assert message in str(info.value)


def test_every_instruction_has_an_expert():
    from metaworld.policies import ENV_POLICY_MAP

    assert {f"{t}-v3" for t in ms.INSTRUCTIONS} <= set(ENV_POLICY_MAP)


# -- action parsing ----------------------------------------------------------


def test_parse_actions_ok():
    a = ms.parse_actions("action", pa.array([0.1, 0.2, 0.3, 0.4], pa.float32()), {})
    assert a.shape == (1, 4) and a.dtype == np.float32
    chunk = pa.array(np.arange(12, dtype=np.float32) / 12)
    assert ms.parse_actions("action_chunk", chunk, {"shape": [3, 4]}).shape == (3, 4)


@pytest.mark.parametrize(
    "port, value, meta, message",
    [
        ("action", [0.0, 0.0, 0.0], {}, "input 'action': expected 4 values, got 3"),
        (
            "action",
            [0.0, float("nan"), 0.0, 0.0],
            {},
            "expected finite values, got 1 NaN/inf",
        ),
        (
            "action",
            ["a", "b", "c", "d"],
            {},
            "expected a flat float32 array, got arrow type string",
        ),
        ("action", [0.0, None, 0.0, 0.0], {}, "expected no nulls, got 1"),
        (
            "action",
            [0.0] * 4,
            {"shape": [2, 2]},
            "expected metadata shape [4], got [2, 2]",
        ),
        ("action_chunk", [0.0] * 8, {}, "expected metadata shape [K, 4], got none"),
        (
            "action_chunk",
            [0.0] * 8,
            {"shape": [2, 3]},
            "shape [K, 4] with K >= 1, got [2, 3]",
        ),
        ("action_chunk", [0.0] * 8, {"shape": [3, 4]}, "expected 3*4 = 12 values"),
    ],
)
def test_parse_actions_errors(port, value, meta, message):
    with pytest.raises(ms.InputError) as info:
        ms.parse_actions(port, pa.array(value), meta)
    assert message in str(info.value)


# -- simulator ---------------------------------------------------------------


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    results = tmp_path_factory.mktemp("results") / "results.jsonl"
    env = dict(BASE_ENV, MAX_STEPS="100", RESULTS=str(results))
    s = ms.MetaWorldSim(ms.SimConfig.from_env(env))
    yield s
    s.close()


@pytest.fixture(scope="module")
def expert():
    import metaworld_expert

    return metaworld_expert.Expert()


def test_reset_observation(sim):
    obs = sim.reset(0)
    out = sim.observation()
    assert list(out) == OBS_PORTS
    for port in OBS_PORTS[:2]:
        assert out[port].shape == (64, 64, 3) and out[port].dtype == np.uint8
        assert out[port].flags.c_contiguous and out[port].std() > 5  # not blank
    assert out["state"].dtype == np.float32 and out["obs_full"].dtype == np.float32
    np.testing.assert_array_equal(out["state"], obs[:4].astype(np.float32))
    np.testing.assert_array_equal(out["obs_full"], obs.astype(np.float32))
    assert (sim.episode, sim.t, sim.task, sim.task_index, sim.seed) == (
        0,
        0,
        "reach",
        0,
        0,
    )


def test_corner4_is_rotated_180(sim):
    sim.reset(0)
    raw_renderer = sim._renderer
    raw_renderer.update_scene(sim._env.unwrapped.data, camera="corner4")
    raw = raw_renderer.render()  # scene flags differ slightly; compare loosely
    flipped = sim.render("corner4")
    same = np.abs(flipped.astype(int) - raw[::-1, ::-1].astype(int)).mean()
    unflipped = np.abs(flipped.astype(int) - raw.astype(int)).mean()
    assert same < 5 < unflipped


def test_expert_reaches_success(sim, expert):
    sim.reset(1)
    for _ in range(sim.config.max_steps):
        meta = {"task": sim.task}
        action = expert.act(pa.array(sim.observation()["obs_full"]), meta)
        result = sim.step(action)
        if result.ended:
            break
    assert result.reason == "success" and result.first_success
    assert sim.succeeded and sim.t < sim.config.max_steps
    # The distance the success test thresholds: the fingers' centre (reach) or the
    # puck (push) to the goal.
    base = sim._env.unwrapped
    subject = base.tcp_center if sim.task == "reach" else sim.obs[4:7]
    assert sim.distance == pytest.approx(np.linalg.norm(subject - base._target_pos), abs=1e-6)
    assert sim.distance <= 0.05 and sim.min_distance <= sim.distance


def test_seeding(sim):
    rng = np.random.default_rng(0)
    first = sim.reset(0).copy()
    for _ in range(20):
        sim.step(rng.uniform(-1, 1, 4))
    other = sim.reset(1).copy()
    again = sim.reset(0).copy()
    np.testing.assert_array_equal(first, again)  # independent of history
    assert not np.allclose(first, other)
    # Another process-level instance with the same SEED agrees; SEED=1 differs.
    fresh = ms.MetaWorldSim(ms.SimConfig.from_env(dict(BASE_ENV, RENDER="0")))
    np.testing.assert_array_equal(fresh.reset(0), first)
    seeded = ms.MetaWorldSim(
        ms.SimConfig.from_env(dict(BASE_ENV, RENDER="0", SEED="1"))
    )
    assert not np.allclose(seeded.reset(0), first)
    fresh.close()
    seeded.close()


def test_timings_record_one_latency_per_control_step(tmp_path):
    timings = tmp_path / "timings.jsonl"
    env = dict(BASE_ENV, RENDER="0", MAX_STEPS="3", EPISODES_PER_TASK="1", TASKS="reach")
    cfg = ms.SimConfig.from_env(dict(env, TIMINGS=str(timings)))
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda *a: None)
    node.start()
    for _ in range(3):
        node.on_input("action", pa.array([0.0] * 4, pa.float32()), {"episode": 0})
    node.on_input("action", pa.array([0.0] * 4, pa.float32()), {"episode": 0})  # after the run: ignored
    node.close()
    rows = [json.loads(line) for line in timings.read_text().splitlines()]
    assert [(r["episode"], r["step"]) for r in rows] == [(0, 0), (0, 1), (0, 2)]
    assert all(0.0 <= r["latency_ms"] < 60_000 for r in rows)


def test_a_lost_observation_is_sent_again_and_a_late_duplicate_action_is_dropped():
    """RESEND_MS: the tick re-sends the awaited observation (the same arrays and metadata,
    the instruction with it) only once the action is overdue; an answer for a step already
    executed is dropped, so a re-sent observation answered twice steps the sim once."""
    env = dict(BASE_ENV, RENDER="0", MAX_STEPS="5", EPISODES_PER_TASK="1", TASKS="reach", RESEND_MS="3000")
    send = Recorder()
    node = ms.SimNode(ms.MetaWorldSim(ms.SimConfig.from_env(env)), send)
    node.start()
    first = send.take()
    obs_ports = ["state", "obs_full"]  # RENDER=0: no camera images
    assert [m[0] for m in first] == ["episode", "instruction"] + obs_ports
    t0 = node._awaiting_since
    assert not node.on_tick(t0 + 2.9) and send.take() == []          # not overdue yet
    assert node.on_tick(t0 + 3.1)                                     # overdue: sent again
    again = send.take()
    assert [m[0] for m in again] == ["instruction"] + obs_ports
    for (p1, v1, m1), (p2, v2, m2) in zip(first[1:], again):
        assert p1 == p2 and v1.equals(v2) and m1 == m2
    assert not node.on_tick(t0 + 3.2)                                 # the clock restarted
    assert node.on_tick(t0 + 6.2) and node.resent == 2
    send.take()
    act = pa.array([0.1, 0.0, 0.0, 0.0], pa.float32())
    node.on_input("action", act, {"episode": 0, "step": 0})           # the answer: one step
    assert node.sim.t == 1 and [m[0] for m in send.take()] == obs_ports
    node.on_input("action", act, {"episode": 0, "step": 0})           # its late duplicate
    node.on_input("action", act, {"episode": 0, "step": 0})
    assert node.sim.t == 1 and send.take() == [] and node.stale_actions == 2
    node.on_input("action", act, {"episode": 0, "step": 1})
    assert node.sim.t == 2
    # Off: RESEND_MS=0 never re-sends.
    off = ms.SimNode(ms.MetaWorldSim(ms.SimConfig.from_env(dict(env, RESEND_MS="0"))), Recorder())
    off.start()
    assert not off.on_tick(off._awaiting_since + 1e6)
    node.close()
    off.close()


def test_video_has_one_frame_per_step_and_both_views(tmp_path):
    """VIDEO_DIR: an episode of T steps is a GIF of T + 1 frames (reset .. end), each the
    two views side by side under the caption bar; frame k shows the observation of step k."""
    from PIL import Image

    import video

    env = dict(BASE_ENV, MAX_STEPS="4", EPISODES_PER_TASK="1", TASKS="reach,push", IMAGE_SIZE="32")
    cfg = ms.SimConfig.from_env(dict(env, VIDEO_DIR=str(tmp_path / "videos")))
    sent = []
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda port, value, meta: sent.append((port, value, meta)))
    node.start()
    for ep in range(2):
        for _ in range(4):
            node.on_input("action", pa.array([0.5, -0.5, 0.2, 0.0], pa.float32()), {"episode": ep})
    node.close()
    files = sorted((tmp_path / "videos").iterdir())
    assert [f.name for f in files] == ["ep0000-reach-failure.gif", "ep0001-push-failure.gif"]
    assert [r["video"] for r in node.results] == [str(f) for f in files]
    first_corner = next(np.asarray(v).reshape(32, 32, 3) for p, v, m in sent if p == "image_corner4" and m["episode"] == 0)
    first_gripper = next(np.asarray(v).reshape(32, 32, 3) for p, v, m in sent if p == "image_gripper" and m["episode"] == 0)
    with Image.open(files[0]) as gif:
        assert gif.n_frames == 4 + 1
        assert gif.size == (2 * 32, 32 + video.BAR)
        gif.seek(0)
        frame = np.asarray(gif.convert("RGB"))
    # The reset frame holds the sent views (GIF quantises colours: compare loosely).
    for view, x in ((first_corner, 0), (first_gripper, 32)):
        diff = np.abs(frame[video.BAR :, x : x + 32].astype(int) - view.astype(int)).mean()
        assert diff < 12, f"view at x={x} differs from the sent image by {diff:.1f} on average"
    with Image.open(files[0]) as gif:
        gif.seek(4)
        last = np.asarray(gif.convert("RGB"))
    assert np.abs(last[video.BAR :].astype(int) - frame[video.BAR :].astype(int)).mean() > 1.0, "the arm moved"
    with pytest.raises(ms.ConfigError, match="VIDEO_DIR.*RENDER=1"):
        ms.SimConfig.from_env(dict(env, RENDER="0", VIDEO_DIR=str(tmp_path)))
    # VIDEO_STRIDE 3 over 4 steps: steps 0 and 3, and the last (4).
    cfg = ms.SimConfig.from_env(dict(env, TASKS="reach", VIDEO_DIR=str(tmp_path / "strided"), VIDEO_STRIDE="3"))
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda *a: None)
    node.start()
    for _ in range(4):
        node.on_input("action", pa.array([0.5, -0.5, 0.2, 0.0], pa.float32()), {"episode": 0})
    node.close()
    with Image.open(tmp_path / "strided" / "ep0000-reach-failure.gif") as gif:
        assert gif.n_frames == 3


def test_max_steps_ends_episode():
    cfg = ms.SimConfig.from_env(dict(BASE_ENV, RENDER="0", MAX_STEPS="3"))
    s = ms.MetaWorldSim(cfg)
    s.reset(0)
    results = [s.step(np.zeros(4)) for _ in range(3)]
    assert [r.ended for r in results] == [False, False, True]
    assert results[-1].reason == "max_steps"
    s.close()


# -- message sequencing --------------------------------------------------------


class Recorder:
    """Stands in for dora's node.send_output."""

    def __init__(self):
        self.messages: list[tuple[str, pa.Array, dict]] = []

    def __call__(self, port, value, metadata):
        assert isinstance(value, pa.Array)
        self.messages.append((port, value, dict(metadata)))

    def take(self):
        out, self.messages = self.messages, []
        return out


def test_node_messages(sim, expert, capsys):
    """Message order and metadata; a full run driven by the expert (closes `sim`)."""
    cfg = sim.config
    send = Recorder()
    node = ms.SimNode(sim, send)
    node.start()
    msgs = send.take()
    assert [m[0] for m in msgs] == ["episode", "instruction"] + OBS_PORTS
    assert msgs[0][1].to_pylist() == ["reset"] and msgs[0][2]["seed"] == 0
    assert msgs[1][1].to_pylist() == [ms.INSTRUCTIONS["reach"]]
    for port, value, meta in msgs:
        assert (meta["episode"], meta["step"], meta["task"], meta["task_index"]) == (
            0,
            0,
            "reach",
            0,
        )
    port, image, meta = msgs[2]
    assert image.type == pa.uint8() and len(image) == 64 * 64 * 3
    assert meta["shape"] == [64, 64, 3] and meta["encoding"] == "rgb8"
    assert (meta["width"], meta["height"], meta["dtype"]) == (64, 64, "uint8")
    assert msgs[4][2]["shape"] == [4] and msgs[5][2]["shape"] == [39]
    assert msgs[5][1].type == pa.float32()

    node.on_input("action", pa.array([0.0, 0.0, 0.0]), {})  # bad: dropped
    node.on_input("action", pa.array([0.0] * 4, pa.float32()), {"episode": 7})  # stale
    assert send.take() == [] and sim.t == 0
    assert "input 'action': expected 4 values, got 3" in capsys.readouterr().err

    chunk = pa.array(np.zeros(8, dtype=np.float32))
    node.on_input("action_chunk", chunk, {"shape": [2, 4], "episode": 0})
    msgs = send.take()
    assert [m[0] for m in msgs] == OBS_PORTS and msgs[0][2]["step"] == 2

    # Drive the whole run with the expert.
    obs, events = msgs[-1], []
    for _ in range(cfg.num_episodes * cfg.max_steps):
        if node.finished:
            break
        node.on_input(
            "action",
            pa.array(expert.act(obs[1], obs[2])),
            {"episode": obs[2]["episode"]},
        )
        for m in send.take():
            if m[0] == "obs_full":
                obs = m
            elif m[0] == "episode":
                events.append((m[1].to_pylist()[0], m[2]))
    else:
        pytest.fail("run did not finish")
    names = [e for e, _ in events]
    assert names.count("reset") == 3 and names.count("done") == 4
    assert names[-1] == "end_of_run"
    done = [m for e, m in events if e == "done"]
    assert [m["episode"] for m in done] == [0, 1, 2, 3]
    assert all(m["success"] for m in done)
    rows = [json.loads(line) for line in Path(cfg.results).read_text().splitlines()]
    assert [r["episode"] for r in rows] == [0, 1, 2, 3]
    assert set(rows[0]) == {
        "task", "task_index", "episode", "seed", "success", "steps", "final_distance", "min_distance"
    }
    # Successes stop at the step that crossed Meta-World's threshold (5 cm for both tasks);
    # the closest approach is never farther than the end.
    assert all(r["min_distance"] <= r["final_distance"] <= 0.05 for r in rows)
    assert [r["task"] for r in rows] == ["reach", "reach", "push", "push"]
    assert all(r["success"] and r["steps"] == m["steps"] for r, m in zip(rows, done))
    node.close()


# -- expert node -------------------------------------------------------------


def test_expert_rejects_bad_input(expert):
    import metaworld_expert

    obs = pa.array(np.zeros(39, dtype=np.float32))
    with pytest.raises(
        metaworld_expert.InputError, match="expected 39 non-null values, got 4"
    ):
        expert.act(pa.array(np.zeros(4, dtype=np.float32)), {"task": "reach"})
    with pytest.raises(
        metaworld_expert.InputError, match="task 'fly' has no scripted expert"
    ):
        expert.act(obs, {"task": "fly"})
    with pytest.raises(metaworld_expert.InputError, match="expected metadata 'task'"):
        expert.act(obs, {})
    action = expert.act(obs, {"task": "push"})
    assert action.shape == (4,) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1)
    meta = metaworld_expert.action_metadata({"episode": 3, "step": 7, "task": "push"})
    assert meta == {"dtype": "float32", "shape": [4], "episode": 3, "step": 7}


def test_action_noise_is_seeded_held_and_spares_the_gripper():
    """ACTION_NOISE: the executed x/y/z action gets held, seeded noise; the gripper none."""
    env = dict(BASE_ENV, RENDER="0", ACTION_NOISE="0.5", ACTION_NOISE_HOLD="5")
    noisy = ms.MetaWorldSim(ms.SimConfig.from_env(env))
    clean = ms.MetaWorldSim(ms.SimConfig.from_env(dict(BASE_ENV, RENDER="0")))
    draws, paths = [], []
    for _ in range(2):
        noisy.reset(0)
        steps = []
        for _ in range(10):
            noisy.step(np.zeros(4))
            steps.append(noisy._noise.copy())
        draws.append(steps)
        paths.append(noisy.obs[:3].copy())
    clean.reset(0)
    for _ in range(10):
        clean.step(np.zeros(4))
    np.testing.assert_array_equal(paths[0], paths[1])  # seeded by the episode
    np.testing.assert_array_equal(draws[0][0], draws[0][4])  # held for 5 steps
    assert not np.array_equal(draws[0][4], draws[0][5])  # then redrawn
    assert np.linalg.norm(paths[0] - clean.obs[:3]) > 0.01  # it moved the hand
    assert noisy._noise.shape == (3,)  # x/y/z only: the gripper is not perturbed
    for bad in ("-0.1", "nan", "x"):
        with pytest.raises(ms.ConfigError, match="ACTION_NOISE="):
            ms.SimConfig.from_env(dict(BASE_ENV, ACTION_NOISE=bad))
    # ACTION_NOISE_TASKS: only the listed tasks are perturbed.
    only_push = ms.MetaWorldSim(ms.SimConfig.from_env(dict(env, ACTION_NOISE_TASKS="push")))
    only_push.reset(0)  # a reach episode: clean
    for _ in range(10):
        only_push.step(np.zeros(4))
    np.testing.assert_array_equal(only_push.obs, clean.obs)
    only_push.close()
    with pytest.raises(ms.ConfigError, match="ACTION_NOISE_TASKS='drawer-open'"):
        ms.SimConfig.from_env(dict(BASE_ENV, ACTION_NOISE_TASKS="drawer-open"))
    noisy.close()
    clean.close()


# -- a newcomer's machine without GL (issue K item 5) -------------------------

_GL_CHILD = """
import json, sys
sys.path.insert(0, {here!r})
import metaworld_sim as ms
broken = set(sys.argv[1].split(","))
ms._probe_gl = lambda backend: f"{{backend}} is missing" if backend in broken else None
try:
    print(json.dumps({{"backend": ms.configure_gl(ms.SimConfig.from_env({{}}))}}))
except RuntimeError as exc:
    print(json.dumps({{"error": str(exc)}}))
"""


@pytest.mark.parametrize(
    "broken, expect",
    [
        ("", {"backend": "egl"}),
        ("egl", {"backend": "osmesa"}),
        ("egl,osmesa", None),
    ],
)
def test_gl_backend_falls_back_and_names_the_packages(broken, expect):
    """No EGL -> OSMesa; neither -> one error naming the apt packages and RENDER=0."""
    import os
    import subprocess

    here = str(Path(__file__).resolve().parent)
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run(
        [sys.executable, "-c", _GL_CHILD.format(here=here), broken],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    if expect is not None:
        assert got == expect
    else:
        msg = got["error"]
        assert "EGL failed (egl is missing)" in msg and "OSMesa failed (osmesa is missing)" in msg
        assert "libegl1" in msg and "libosmesa6" in msg and "RENDER=0" in msg


def _tiny_dataset(root: Path, size: int) -> dict[tuple[int, int], tuple[int, int, int]]:
    """A LeRobot-shaped dataset of 2 episodes x 3 frames whose corner4 images are flat
    colours; returns (episode, frame) -> colour."""
    import io

    import pyarrow.parquet as pq
    from PIL import Image

    colours, cells, eps, ts = {}, [], [], []
    for e in range(2):
        for t in range(3):
            c = (40 + 100 * e, 30 + 60 * t, 200 - 50 * t)
            buf = io.BytesIO()
            Image.new("RGB", (size, size), c).save(buf, format="PNG")
            colours[(e, t)] = c
            # Episode 0's frame 2 is damaged (not an image).
            cells.append({"bytes": b"not a png" if (e, t) == (0, 2) else buf.getvalue(), "path": None})
            eps.append(e)
            ts.append(t)
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"features": {"observation.images.corner4": {"dtype": "image"}}}))
    (root / "data" / "chunk-000").mkdir(parents=True)
    table = pa.table({"observation.images.corner4": cells, "episode_index": eps, "frame_index": ts})
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet", row_group_size=3)
    return colours


def test_video_memory_panel_shows_the_retrieved_dataset_frame(tmp_path, capsys):
    """MEMORY_FRAMES + VIDEO_DIR: a third panel holds the dataset frame of the action prior's
    latest best match (black before the first one and for a match the dataset lacks)."""
    from PIL import Image

    import video

    colours = _tiny_dataset(tmp_path / "ds", 32)
    env = dict(BASE_ENV, MAX_STEPS="4", EPISODES_PER_TASK="1", TASKS="reach", IMAGE_SIZE="32")
    cfg = ms.SimConfig.from_env(dict(env, VIDEO_DIR=str(tmp_path / "v"), MEMORY_FRAMES=str(tmp_path / "ds")))
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda *a: None)
    node.start()
    act = pa.array([0.5, -0.5, 0.2, 0.0], pa.float32())
    prior = pa.array(np.zeros(40, np.float32))
    node.on_input("action", act, {"episode": 0})  # step 1: no match yet
    node.on_input("memory", prior, {"episode": 0, "step": 1, "match_episode": 1, "match_t": 2, "similarity": 0.93})
    node.on_input("action", act, {"episode": 0})  # step 2: episode 1 frame 2
    node.on_input("memory", prior, {"episode": 0, "step": 2, "match_episode": 1, "match_t": 7})  # not in the dataset
    node.on_input("action", act, {"episode": 0})  # step 3: black again
    node.on_input("memory", prior, {"episode": 0, "step": 3, "match_episode": "x"})  # malformed: dropped
    node.on_input("memory", prior, {"episode": 0, "step": 3, "match_episode": 0, "match_t": 2})  # damaged frame
    node.on_input("action", act, {"episode": 0})  # step 4 (the last): still black
    node.close()
    err = capsys.readouterr().err
    assert "expected integer match_episode/match_t" in err and "cannot read episode 0 frame 2" in err, err
    with Image.open(tmp_path / "v" / "ep0000-reach-failure.gif") as gif:
        assert gif.n_frames == 4 + 1
        assert gif.size == (3 * 32, 32 + video.BAR)
        panels = []
        for k in range(5):
            gif.seek(k)
            # Below the label, inside the third panel.
            panels.append(np.asarray(gif.convert("RGB"))[video.BAR + 14 :, 64:].reshape(-1, 3).mean(0))
    want = np.array(colours[(1, 2)], float)
    assert np.all(panels[0] < 3) and np.all(panels[1] < 3), "no match before the first plan's answer"
    assert np.abs(panels[2] - want).max() < 12, f"{panels[2]} vs {want}"
    assert all(np.all(p < 3) for p in panels[3:]), "a match the dataset lacks shows black"
    with pytest.raises(ms.ConfigError, match="MEMORY_FRAMES.*meta/info.json"):
        ms.SimConfig.from_env(dict(env, VIDEO_DIR=str(tmp_path), MEMORY_FRAMES=str(tmp_path / "nowhere")))


def test_video_future_panel_shows_each_prediction_from_its_target_step(tmp_path, capsys):
    """FUTURE_PANEL + VIDEO_DIR: a third panel holds the pixel-future node's predicted frame
    made at plan step t for t + Delta, from frame t + Delta on until the next prediction's
    target, even when it arrives after that frame was recorded; black before the first one.
    Late predictions of another episode and malformed ones are dropped."""
    from PIL import Image

    import video

    env = dict(BASE_ENV, MAX_STEPS="6", EPISODES_PER_TASK="1", TASKS="reach", IMAGE_SIZE="32")
    cfg = ms.SimConfig.from_env(dict(env, VIDEO_DIR=str(tmp_path / "v"), FUTURE_PANEL="1"))
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda *a: None)
    node.start()
    act = pa.array([0.5, -0.5, 0.2, 0.0], pa.float32())
    red, blue = np.zeros((16, 16, 3), np.uint8), np.zeros((16, 16, 3), np.uint8)
    red[..., 0], blue[..., 2] = 200, 220

    def future(image, step, target, episode=0, **extra):
        meta = {"episode": episode, "step": step, "target": target, "width": 16, "height": 16, "encoding": "rgb8"}
        node.on_input("future", pa.array(image.ravel()), {**meta, "r_lat": 0.12, "best_sim": 0.98, **extra})

    node.on_input("action", act, {"episode": 0})  # step 1
    future(red, 0, 2)  # made at plan step 0 for step 2
    for _ in range(3):
        node.on_input("action", act, {"episode": 0})  # steps 2..4
    future(blue, 2, 4)  # arrives after frame 4 was recorded: still shown from 4 on
    future(red, 2, 3, episode=7)  # another episode's: dropped
    future(red[:8], 2, 3)  # 8 rows for a 16x16 image: dropped with an error
    future(red, 2, 3, width="16")  # malformed metadata: dropped with an error
    for _ in range(2):
        node.on_input("action", act, {"episode": 0})  # steps 5, 6 (the last)
    node.close()
    assert node.results[0]["future_frames"] == 2
    assert "gate_plans" not in node.results[0], "no gate input, no gate counts"
    err = capsys.readouterr().err
    assert "expected 16x16x3 uint8" in err and "expected integer step/target/width/height" in err, err
    with Image.open(tmp_path / "v" / "ep0000-reach-failure.gif") as gif:
        assert gif.n_frames == 6 + 1
        assert gif.size == (3 * 32, 32 + video.BAR)
        panels = []
        for k in range(7):
            gif.seek(k)
            # Below the two-line label, inside the third panel.
            panels.append(np.median(np.asarray(gif.convert("RGB"))[video.BAR + 24 :, 64:].reshape(-1, 3), 0))
    assert np.all(panels[0] < 3) and np.all(panels[1] < 3), "nothing before the first target"
    for k in (2, 3):
        assert np.abs(panels[k] - [200, 0, 0]).max() < 12, f"frame {k}: {panels[k]}"
    for k in (4, 5, 6):
        assert np.abs(panels[k] - [0, 0, 220]).max() < 12, f"frame {k}: {panels[k]}"
    # Without FUTURE_PANEL the input is ignored and the video keeps two panels.
    cfg = ms.SimConfig.from_env(dict(env, VIDEO_DIR=str(tmp_path / "off")))
    node = ms.SimNode(ms.MetaWorldSim(cfg), lambda *a: None)
    node.start()
    node.on_input("future", pa.array(red.ravel()), {"episode": 0, "step": 0, "target": 0, "width": 16, "height": 16})
    for _ in range(6):
        node.on_input("action", act, {"episode": 0})
    node.close()
    with Image.open(next((tmp_path / "off").iterdir())) as gif:
        assert gif.size == (2 * 32, 32 + video.BAR)


def test_gate_input_is_counted_per_episode(capsys):
    """Input `gate` (the pixel-future node's m_t per plan, metadata r_lat): each episode's row
    counts the plans, the openings and the mean r_lat; another episode's and malformed ones
    are dropped."""
    env = dict(BASE_ENV, MAX_STEPS="3", EPISODES_PER_TASK="1", TASKS="reach,push", IMAGE_SIZE="32")
    node = ms.SimNode(ms.MetaWorldSim(ms.SimConfig.from_env(env)), lambda *a: None)
    node.start()
    act = pa.array([0.5, -0.5, 0.2, 0.0], pa.float32())
    gate = lambda m, ep=0, **meta: node.on_input("gate", pa.array([m], pa.float32()), {"episode": ep, **meta})
    gate(1.0, r_lat=0.2)
    gate(0.0, r_lat=0.1)
    gate(1.0, ep=1, r_lat=0.5)  # not the running episode: dropped
    gate(0.5, r_lat=0.1)  # not 0 or 1
    gate(1.0, r_lat=float("nan"))
    for _ in range(3):
        node.on_input("action", act, {"episode": 0})
    gate(1.0, ep=1, r_lat=0.4)
    for _ in range(3):
        node.on_input("action", act, {"episode": 1})
    node.close()
    first, second = node.results
    assert (first["gate_plans"], first["gate_open"]) == (2, 1) and abs(first["r_lat_mean"] - 0.15) < 1e-9
    assert (second["gate_plans"], second["gate_open"], second["r_lat_mean"]) == (1, 1, 0.4)
    assert capsys.readouterr().err.count("input 'gate'") == 2
