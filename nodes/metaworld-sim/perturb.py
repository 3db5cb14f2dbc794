"""LIBERO-Plus-style perturbations of the Meta-World scene (issue M).

Each kind is a real change of the rendered scene, the robot or the
instruction, drawn once per episode from a generator seeded by
(PERTURB_SEED, the episode's environment seed), so a run is reproducible and
the same episode gets the same perturbation whatever other kinds are on:

    camera      the corner4 camera moved by up to 3 cm and turned by up to 5 deg
    lighting    scene lights: intensity x [0.4, 1.6], direction turned by up to
                30 deg, colour tinted by up to 25%; the headlight dimmed or raised
    background  table and floor colour (their textures tinted with a random colour)
    noise       Gaussian blur (sigma 0.8 px) and pixel noise (sigma 8 of 255) on
                every rendered frame, both cameras
    robot       the hand's start position moved by up to 5 cm in x/y and 3 cm in z
    language    a paraphrase of the task's instruction (never the training string)

The amounts above are the defaults at PERTURB_STRENGTH=1; the strength scales
every one of them (0 = clean). Nothing here needs dora.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

KINDS = ("camera", "lighting", "background", "noise", "robot", "language")

# Full-strength amounts (PERTURB_STRENGTH=1).
CAMERA_SHIFT_M = 0.03
CAMERA_TURN_DEG = 5.0
LIGHT_GAIN = (0.4, 1.6)
LIGHT_TURN_DEG = 30.0
LIGHT_TINT = 0.25
BLUR_SIGMA_PX = 0.8
NOISE_SIGMA = 8.0
HAND_SHIFT_M = (0.05, 0.05, 0.03)
PERTURBED_CAMERA = "corner4"
BACKGROUND_MATERIALS = ("basic_floor", "table_wood", "table_col")

# Paraphrases of the default tasks' instructions (metaworld_sim.INSTRUCTIONS):
# none of them is the training string.
PARAPHRASES: dict[str, tuple[str, ...]] = {
    "reach": (
        "bring the gripper to the target position",
        "move the hand to where the goal is",
        "put the end effector at the goal",
    ),
    "push": (
        "slide the puck over to the goal",
        "push the puck until it reaches the target",
        "move the puck to the goal by pushing it",
    ),
    "pick-place": (
        "grab the puck and put it down at the goal",
        "lift the puck and place it on the target",
        "pick the puck up and set it at the goal position",
    ),
    "drawer-open": (
        "open the drawer",
        "pull the drawer out",
        "slide the drawer open by pulling it",
    ),
    "button-press-topdown": (
        "push the button down from the top",
        "press down on the button from above",
        "press the button from above",
    ),
}


class PerturbError(ValueError):
    """PERTURB or PERTURB_STRENGTH has an invalid value."""


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    kinds: tuple[str, ...] = ()
    strength: float = 1.0
    seed: int = 0

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "PerturbConfig":
        raw = env.get("PERTURB", "").strip()
        kinds: tuple[str, ...] = ()
        if raw and raw not in ("none", "clean"):
            kinds = tuple(k.strip() for k in raw.split(",") if k.strip())
            if raw == "all":
                kinds = KINDS
            for k in kinds:
                if k not in KINDS:
                    raise PerturbError(
                        f"PERTURB={raw!r}: unknown perturbation {k!r}; expected a comma list of "
                        f"{', '.join(KINDS)} (or 'all', or empty for none)"
                    )
            if len(set(kinds)) != len(kinds):
                raise PerturbError(f"PERTURB={raw!r}: expected each perturbation at most once")
        strength = number_var(env, "PERTURB_STRENGTH", 1.0, float, 0.0, 3.0, "a number in [0, 3]")
        seed = int(number_var(env, "PERTURB_SEED", 0, int, 0, None, "an integer >= 0"))
        return cls(kinds=kinds, strength=strength, seed=seed)

    @property
    def active(self) -> bool:
        return bool(self.kinds) and self.strength > 0


def number_var(env: Mapping[str, str], name: str, default: float, cast: Any, lo: float, hi: float | None, expected: str) -> float:
    """Env var `name` as `cast` within [lo, hi] (finite), `default` when unset; PerturbError otherwise."""
    raw = env.get(name, "").strip()
    if raw == "":
        return default
    try:
        value = cast(raw)
    except ValueError:
        raise PerturbError(f"{name}={raw!r}: expected {expected}") from None
    if not (np.isfinite(value) and value >= lo and (hi is None or value <= hi)):
        raise PerturbError(f"{name}={raw!r}: expected {expected}")
    return value


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / max(np.linalg.norm(v), 1e-12)


def _axis_angle_quat(axis: np.ndarray, deg: float) -> np.ndarray:
    half = np.deg2rad(deg) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def _rotate(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """Rodrigues rotation of vector v about unit axis by deg degrees."""
    t = np.deg2rad(deg)
    return v * np.cos(t) + np.cross(axis, v) * np.sin(t) + axis * np.dot(axis, v) * (1 - np.cos(t))


@dataclasses.dataclass
class Draw:
    """The parameters of one episode's perturbation (all kinds are drawn,
    in a fixed order, so each kind's draw does not depend on the others)."""

    camera_shift: np.ndarray
    camera_axis: np.ndarray
    camera_deg: float
    light_gain: np.ndarray
    light_axis: np.ndarray
    light_deg: float
    light_tint: np.ndarray
    headlight_gain: float
    background_rgb: np.ndarray
    hand_shift: np.ndarray
    paraphrase: int
    noise_seed: int

    @classmethod
    def sample(cls, rng: np.random.Generator, strength: float, n_lights: int) -> "Draw":
        s = strength
        lo, hi = LIGHT_GAIN
        return cls(
            camera_shift=_unit(rng) * rng.uniform(0.5, 1.0) * CAMERA_SHIFT_M * s,
            camera_axis=_unit(rng),
            camera_deg=rng.uniform(0.5, 1.0) * CAMERA_TURN_DEG * s * rng.choice([-1.0, 1.0]),
            light_gain=np.exp(rng.uniform(np.log(lo), np.log(hi), size=max(n_lights, 1)) * s),
            light_axis=_unit(rng),
            light_deg=rng.uniform(0.5, 1.0) * LIGHT_TURN_DEG * s,
            light_tint=1.0 + rng.uniform(-LIGHT_TINT, LIGHT_TINT, size=3) * s,
            headlight_gain=float(np.exp(rng.uniform(np.log(lo), np.log(hi)) * s)),
            background_rgb=rng.uniform(0.15, 1.0, size=(len(BACKGROUND_MATERIALS), 3)),
            hand_shift=rng.uniform(-1, 1, size=3) * np.array(HAND_SHIFT_M) * s,
            paraphrase=int(rng.integers(0, 3)),
            noise_seed=int(rng.integers(0, 2**31)),
        )

    def summary(self, kinds: tuple[str, ...]) -> dict[str, Any]:
        """What was applied, for the episode's results line."""
        out: dict[str, Any] = {}
        if "camera" in kinds:
            out["camera_shift_cm"] = round(float(np.linalg.norm(self.camera_shift)) * 100, 2)
            out["camera_turn_deg"] = round(abs(self.camera_deg), 2)
        if "lighting" in kinds:
            out["light_gain"] = [round(float(g), 3) for g in self.light_gain]
            out["light_turn_deg"] = round(self.light_deg, 2)
        if "robot" in kinds:
            out["hand_shift_cm"] = [round(float(x) * 100, 2) for x in self.hand_shift]
        if "language" in kinds:
            out["paraphrase"] = self.paraphrase
        return out


class Perturber:
    """Applies a `PerturbConfig` to a Meta-World env per episode.

    `before_reset` (robot start), `after_reset` (camera, lights, background:
    model fields, restored to their nominal values first), `image` (noise)
    and `instruction` (language) are called by the sim at those points.
    """

    def __init__(self, config: PerturbConfig):
        self.config = config
        self.draw: Draw | None = None
        self._nominal: dict[str, Any] | None = None
        self._model: Any = None
        self._noise_rng: np.random.Generator | None = None

    def on(self, kind: str) -> bool:
        return self.config.active and kind in self.config.kinds

    def _capture(self, env: Any) -> None:
        import mujoco

        base = env.unwrapped
        model = base.model
        if self._model is model:
            return
        self._model = model
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, PERTURBED_CAMERA)
        mats = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in BACKGROUND_MATERIALS]
        self._nominal = {
            "cam": cam,
            "cam_pos": model.cam_pos[cam].copy(),
            "cam_quat": model.cam_quat[cam].copy(),
            "light_diffuse": model.light_diffuse.copy(),
            "light_specular": model.light_specular.copy(),
            "light_dir": model.light_dir.copy(),
            "headlight_diffuse": model.vis.headlight.diffuse.copy(),
            "headlight_ambient": model.vis.headlight.ambient.copy(),
            "mats": [m for m in mats if m >= 0],
            "mat_rgba": model.mat_rgba.copy(),
            "hand_init_pos": np.array(base.hand_init_pos, dtype=np.float64).copy(),
        }

    def new_episode(self, env: Any, episode_seed: int) -> None:
        """Draws this episode's perturbation (call before `before_reset`)."""
        self._capture(env)
        n_lights = int(env.unwrapped.model.nlight)
        rng = np.random.default_rng([self.config.seed, episode_seed])
        self.draw = Draw.sample(rng, self.config.strength, n_lights)
        self._noise_rng = np.random.default_rng(self.draw.noise_seed)

    def before_reset(self, env: Any) -> None:
        """Robot initial state: the hand's start position (read by the env's reset)."""
        base, nom, d = env.unwrapped, self._nominal, self.draw
        if nom is None or d is None:
            return
        hand = nom["hand_init_pos"] + (d.hand_shift if self.on("robot") else 0.0)
        base.hand_init_pos = hand

    def after_reset(self, env: Any) -> None:
        """Camera, lights and background (model fields; nominal values restored first)."""
        model, nom, d = env.unwrapped.model, self._nominal, self.draw
        if nom is None or d is None:
            return
        cam = nom["cam"]
        model.cam_pos[cam] = nom["cam_pos"]
        model.cam_quat[cam] = nom["cam_quat"]
        model.light_diffuse[:] = nom["light_diffuse"]
        model.light_specular[:] = nom["light_specular"]
        model.light_dir[:] = nom["light_dir"]
        model.vis.headlight.diffuse[:] = nom["headlight_diffuse"]
        model.vis.headlight.ambient[:] = nom["headlight_ambient"]
        model.mat_rgba[:] = nom["mat_rgba"]
        if self.on("camera") and cam >= 0:
            model.cam_pos[cam] = nom["cam_pos"] + d.camera_shift
            q = _quat_mul(_axis_angle_quat(d.camera_axis, d.camera_deg), nom["cam_quat"])
            model.cam_quat[cam] = q / np.linalg.norm(q)
        if self.on("lighting"):
            gain = d.light_gain[: model.nlight, None]
            model.light_diffuse[:] = np.clip(nom["light_diffuse"] * gain * d.light_tint, 0, 1)
            model.light_specular[:] = np.clip(nom["light_specular"] * gain, 0, 1)
            for i in range(model.nlight):
                v = _rotate(nom["light_dir"][i], d.light_axis, d.light_deg)
                model.light_dir[i] = v / max(np.linalg.norm(v), 1e-12)
            model.vis.headlight.diffuse[:] = np.clip(nom["headlight_diffuse"] * d.headlight_gain * d.light_tint, 0, 1)
            model.vis.headlight.ambient[:] = np.clip(nom["headlight_ambient"] * d.headlight_gain, 0, 1)
        if self.on("background"):
            s = min(self.config.strength, 1.0)
            for i, m in enumerate(nom["mats"]):
                rgb = nom["mat_rgba"][m, :3] * (1 - s) + d.background_rgb[i] * s
                model.mat_rgba[m, :3] = rgb
        # Camera and light poses in the data follow the model only after this.
        import mujoco

        mujoco.mj_camlight(model, env.unwrapped.data)

    def image(self, image: np.ndarray) -> np.ndarray:
        """Sensor noise on one rendered uint8 HxWx3 frame."""
        if not self.on("noise") or self._noise_rng is None:
            return image
        s = self.config.strength
        x = _blur(image.astype(np.float32), BLUR_SIGMA_PX * s)
        x = x + self._noise_rng.normal(0.0, NOISE_SIGMA * s, size=x.shape)
        return np.clip(np.rint(x), 0, 255).astype(np.uint8)

    def instruction(self, task: str, instruction: str) -> str:
        """The episode's instruction: a paraphrase under `language`."""
        if not self.on("language") or self.draw is None:
            return instruction
        options = PARAPHRASES.get(task)
        if not options:
            return f"please {instruction} now"
        return options[self.draw.paraphrase % len(options)]

    def summary(self) -> dict[str, Any]:
        if not self.config.active or self.draw is None:
            return {}
        return {"kinds": list(self.config.kinds), "strength": self.config.strength, **self.draw.summary(self.config.kinds)}


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of an HxWxC float image (edges replicated)."""
    if sigma <= 0:
        return x
    r = max(1, int(np.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    p = np.pad(x, ((r, r), (0, 0), (0, 0)), mode="edge")
    x = sum(k[i] * p[i : i + x.shape[0]] for i in range(2 * r + 1))
    p = np.pad(x, ((0, 0), (r, r), (0, 0)), mode="edge")
    return sum(k[i] * p[:, i : i + x.shape[1]] for i in range(2 * r + 1))
