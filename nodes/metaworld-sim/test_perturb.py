"""The perturbation suite (perturb.py) in the real Meta-World sim: each kind
changes the rendered frame or the robot state by a stated amount, the same
seed gives the same perturbation, clean runs are untouched, and bad settings
are refused by name."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import metaworld_sim as ms  # noqa: E402
import perturb  # noqa: E402

ms.configure_gl(ms.SimConfig())
pytestmark = pytest.mark.filterwarnings("ignore:Constant.*may be too high")

ENV = {"TASKS": "reach", "EPISODES_PER_TASK": "2", "IMAGE_SIZE": "64"}


def observe(kinds: str, episode: int = 0, strength: str = "1", seed: str = "0"):
    sim = ms.MetaWorldSim(
        ms.SimConfig.from_env(dict(ENV, PERTURB=kinds, PERTURB_STRENGTH=strength, PERTURB_SEED=seed))
    )
    try:
        sim.reset(episode)
        obs = sim.observation()
        return obs, sim.instruction(), sim.perturber.summary()
    finally:
        sim.close()


@pytest.fixture(scope="module")
def clean():
    return observe("")


def diff(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute pixel difference (0..255)."""
    return float(np.mean(np.abs(a.astype(np.float32) - b.astype(np.float32))))


def test_clean_is_the_unperturbed_sim(clean):
    obs, ins, summary = clean
    again = ms.MetaWorldSim(ms.SimConfig.from_env(ENV))
    try:
        again.reset(0)
        ref = again.observation()
    finally:
        again.close()
    for k in ("image_corner4", "image_gripper", "state"):
        assert np.array_equal(obs[k], ref[k]), k
    assert ins == ms.INSTRUCTIONS["reach"] and summary == {}
    # Strength 0 is clean too.
    o0, i0, _ = observe("camera,lighting,noise,robot,language", strength="0")
    assert np.array_equal(o0["image_corner4"], ref["image_corner4"]) and i0 == ins


def test_camera_moves_the_corner_view_only(clean):
    obs, _, s = observe("camera")
    assert 1.5 <= s["camera_shift_cm"] <= 3.0 and 2.5 <= s["camera_turn_deg"] <= 5.0, s
    assert diff(obs["image_corner4"], clean[0]["image_corner4"]) > 3.0
    assert np.array_equal(obs["image_gripper"], clean[0]["image_gripper"])
    assert np.array_equal(obs["state"], clean[0]["state"])


def test_lighting_changes_both_views(clean):
    obs, _, s = observe("lighting")
    assert len(s["light_gain"]) == 3
    for v in ("image_corner4", "image_gripper"):
        assert diff(obs[v], clean[0][v]) > 2.0, v
    assert np.array_equal(obs["state"], clean[0]["state"])


def test_background_recolours_table_and_floor(clean):
    obs, _, _ = observe("background")
    assert diff(obs["image_corner4"], clean[0]["image_corner4"]) > 5.0


def test_noise_is_blur_plus_pixel_noise(clean):
    obs, _, _ = observe("noise")
    for v in ("image_corner4", "image_gripper"):
        blurred = perturb._blur(clean[0][v].astype(np.float32), perturb.BLUR_SIGMA_PX)
        assert diff(blurred, clean[0][v]) > 0.5, v
        # What is left after the blur is the pixel noise: sigma 8 of 255, mean 0 (clipping aside).
        d = obs[v].astype(np.float32) - blurred
        assert 6.5 < float(d.std()) < 9.0 and abs(float(d.mean())) < 1.0, (v, d.std(), d.mean())
    assert np.array_equal(obs["state"], clean[0]["state"])


def test_robot_start_moves_the_hand(clean):
    obs, _, s = observe("robot")
    shift = np.array(s["hand_shift_cm"]) / 100
    assert np.all(np.abs(shift) <= np.array(perturb.HAND_SHIFT_M) + 1e-9)
    moved = obs["state"][:3] - clean[0]["state"][:3]
    assert np.linalg.norm(moved) > 0.005, moved
    # The hand starts near the shifted position (the env settles it for a few frames).
    assert np.allclose(moved, shift, atol=0.02), (moved, shift)


def test_language_paraphrases_never_the_training_string(clean):
    seen = set()
    for e in range(2):
        for seed in range(4):
            _, ins, _ = observe("language", episode=e, seed=str(seed))
            assert ins in perturb.PARAPHRASES["reach"] and ins != ms.INSTRUCTIONS["reach"]
            seen.add(ins)
    assert len(seen) >= 2
    for task, options in perturb.PARAPHRASES.items():
        assert ms.INSTRUCTIONS[task] not in options, task


def test_same_seed_same_perturbation_other_seed_other():
    a, _, sa = observe("camera,lighting,noise")
    b, _, sb = observe("camera,lighting,noise")
    assert sa == sb and np.array_equal(a["image_corner4"], b["image_corner4"])
    c, _, sc = observe("camera,lighting,noise", seed="1")
    assert sc != sa and not np.array_equal(a["image_corner4"], c["image_corner4"])
    d, _, sd = observe("camera,lighting,noise", episode=1)
    assert sd != sa
    # Each kind's draw is independent of which other kinds are on.
    _, _, cam_only = observe("camera")
    assert cam_only["camera_shift_cm"] == sa["camera_shift_cm"]


def test_bad_settings_are_refused_by_name():
    for env, msg in [
        ({"PERTURB": "fog"}, "unknown perturbation 'fog'"),
        ({"PERTURB": "camera,camera"}, "at most once"),
        ({"PERTURB_STRENGTH": "-1"}, "PERTURB_STRENGTH='-1'"),
        ({"PERTURB_STRENGTH": "x"}, "PERTURB_STRENGTH='x'"),
        ({"PERTURB_SEED": "-3"}, "PERTURB_SEED='-3'"),
    ]:
        with pytest.raises(ms.ConfigError, match=msg):
            ms.SimConfig.from_env(dict(ENV, **env))
    assert ms.SimConfig.from_env(dict(ENV, PERTURB="all")).perturb.kinds == perturb.KINDS
