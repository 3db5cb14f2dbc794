"""Meta-World v3 closed-loop simulator as a dora node.

Runs a fixed, seeded sequence of episodes (task by task) and exchanges
observations for actions with a policy node:

    reset -> episode(reset), instruction, observation group (step 0)
    action / action_chunk -> env.step ... -> observation group (step t+1)
    episode end -> episode(done) (+ JSONL results line) -> next reset
    after the last episode -> episode(end_of_run), then the node exits.

The observation group is image_corner4, image_gripper (both only with
RENDER=1), state and obs_full. Every message carries the metadata
`episode`, `step`, `task` and `task_index`; tensors also carry `dtype` and
`shape`, images `encoding`, `width` and `height` (dora-hub convention).

Configuration comes from environment variables, see `SimConfig.from_env`.
The classes below do not need dora: `MetaWorldSim` wraps the environment,
`SimNode` sequences episodes and emits messages through a `send` callable.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perturb import PerturbConfig, PerturbError, Perturber, number_var  # noqa: E402
from memory_frames import MemoryFrames, MemoryFramesError  # noqa: E402
from video import EpisodeVideo  # noqa: E402

LOG = logging.getLogger("metaworld-sim")

NODE_NAME = "metaworld-sim"
DEFAULT_TASKS = "reach,push,pick-place,drawer-open,button-press-topdown"
# Meta-World v3 environments refuse to step past 500 steps per episode.
MAX_PATH_LENGTH = 500
# SEED * SEED_STRIDE + e must stay distinct for every (SEED, e).
SEED_STRIDE = 100_000
ACTION_DIM = 4
OBS_DIM = 39
STATE_DIM = 4
GL_BACKENDS = ("egl", "osmesa", "glx", "glfw")
CAMERAS = {"image_corner4": "corner4", "image_gripper": "gripperPOV"}
# corner4 is mounted upside down in Meta-World's XML; gripperPOV is not
# (its image "up" is world +y, away from the robot base).
FLIPPED_CAMERAS = {"corner4"}

# One instruction per Meta-World v3 task (task name without "-v3").
INSTRUCTIONS: dict[str, str] = {
    "assembly": "pick up the nut and fit it onto the peg",
    "basketball": "pick up the ball and dunk it into the basket",
    "bin-picking": "pick up the cube and move it into the other bin",
    "box-close": "pick up the lid and put it on the box",
    "button-press-topdown": "press the button down from above",
    "button-press-topdown-wall": "press the button down from above behind the wall",
    "button-press": "press the button in from the front",
    "button-press-wall": "press the button in from the front behind the wall",
    "coffee-button": "push the button on the coffee machine",
    "coffee-pull": "pull the mug away from the coffee machine",
    "coffee-push": "push the mug under the coffee machine",
    "dial-turn": "turn the dial all the way around",
    "disassemble": "lift the nut off the peg",
    "door-close": "push the door closed",
    "door-lock": "turn the lock to lock the door",
    "door-open": "pull the door open by its handle",
    "door-unlock": "turn the lock to unlock the door",
    "drawer-close": "push the drawer closed",
    "drawer-open": "pull the drawer open",
    "faucet-close": "turn the faucet handle to close the faucet",
    "faucet-open": "turn the faucet handle to open the faucet",
    "hammer": "pick up the hammer and drive the nail into the wall",
    "hand-insert": "move the gripper down into the hole",
    "handle-press-side": "press the handle down from the side",
    "handle-press": "press the handle down",
    "handle-pull-side": "pull the handle up from the side",
    "handle-pull": "pull the handle up",
    "lever-pull": "pull the lever up",
    "peg-insert-side": "pick up the peg and insert it sideways into the hole",
    "peg-unplug-side": "pull the peg sideways out of the hole",
    "pick-out-of-hole": "pick the peg up out of the hole",
    "pick-place": "pick up the puck and place it at the goal",
    "pick-place-wall": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side": "slide the plate sideways back out of the cabinet",
    "plate-slide-back": "slide the plate back out of the cabinet",
    "plate-slide-side": "slide the plate sideways into the cabinet",
    "plate-slide": "slide the plate into the cabinet",
    "push-back": "push the puck back to the goal",
    "push": "push the puck to the goal",
    "push-wall": "push the puck to the goal around the wall",
    "reach": "move the gripper to the goal position",
    "reach-wall": "move the gripper to the goal position behind the wall",
    "shelf-place": "pick up the puck and place it on the shelf",
    "soccer": "push the ball into the goal",
    "stick-pull": "grasp the stick and pull the box to the goal with it",
    "stick-push": "grasp the stick and push the box to the goal with it",
    "sweep-into": "sweep the puck into the hole",
    "sweep": "sweep the puck off the edge of the table",
    "window-close": "slide the window closed",
    "window-open": "slide the window open",
}


class ConfigError(ValueError):
    """A configuration variable has an invalid value."""


class InputError(ValueError):
    """An input message does not match its port's contract."""


def _log(message: str) -> None:
    print(f"[{NODE_NAME}] {message}", file=sys.stderr, flush=True)


def _int_var(
    env: Mapping[str, str], name: str, default: int, lo: int, hi: int | None = None
) -> int:
    raw = env.get(name, "").strip()
    if raw == "":
        return default
    expected = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
    try:
        value = int(raw)
    except ValueError:
        raise ConfigError(f"{name}={raw!r}: expected {expected}") from None
    if value < lo or (hi is not None and value > hi):
        raise ConfigError(f"{name}={raw!r}: expected {expected}")
    return value


def _flag_var(env: Mapping[str, str], name: str, default: bool) -> bool:
    raw = env.get(name, "").strip().lower()
    if raw == "":
        return default
    if raw in ("1", "true"):
        return True
    if raw in ("0", "false"):
        return False
    raise ConfigError(f"{name}={env[name]!r}: expected 0 or 1")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Run configuration, parsed from the node's environment."""

    tasks: tuple[str, ...] = tuple(DEFAULT_TASKS.split(","))
    episodes_per_task: int = 10
    seed: int = 0
    max_steps: int = 200
    image_size: int = 128
    stop_on_success: bool = True
    render: bool = True
    results: str = ""
    timings: str = ""
    # VIDEO_DIR: one GIF per episode (video.py); off when empty. VIDEO_STRIDE: keep every k-th step.
    video_dir: str = ""
    video_stride: int = 1
    # MEMORY_FRAMES: the LeRobot dataset the memory bank was built from; with VIDEO_DIR the
    # video gets a third panel, the frame of the action prior's best match (input `memory`).
    memory_frames: str = ""
    # FUTURE_PANEL=1: with VIDEO_DIR one more panel, the pixel head's predicted frame at the
    # steps the trigger gate opened (input `future`, from the pixel-future node).
    future_panel: bool = False
    mujoco_gl: str = "egl"
    # (i, n): this process runs the global episodes e with e % n == i (parallel
    # dataset generation; seeds and tasks stay those of the whole run).
    shard: tuple[int, int] = (0, 1)
    # PERTURB / PERTURB_STRENGTH / PERTURB_SEED (perturb.py); clean by default.
    perturb: PerturbConfig = PerturbConfig()
    # ACTION_NOISE / ACTION_NOISE_HOLD: Gaussian noise of this std added to the executed
    # x/y/z action (not the gripper), redrawn every HOLD steps and held in between, seeded
    # by the episode's seed. For demonstrations (DART-style): the sim executes the noisy
    # action while the recorder keeps the expert's clean one, so the data holds states off
    # the expert's path labelled with the expert's correction. 0 (off) by default.
    action_noise: float = 0.0
    action_noise_hold: int = 10
    # ACTION_NOISE_TASKS: the tasks that get it (comma list; empty: every task). The
    # scripted push, pick-place and drawer-open experts mostly fail under std 0.5 held 10
    # steps (3%, 33% and 43% kept in a partial run), reach keeps 96%.
    action_noise_tasks: tuple[str, ...] = ()
    # RESEND_MS: with a `tick` input (a dora timer), an observation left without its action
    # for this long is sent again, the same message (instruction included), so a message lost
    # on the way to the policy (dora's inter-daemon and direct zenoh paths drop under load)
    # costs a delay, not the run. 0 turns it off. An action whose `step` metadata is not the
    # step the sim is at (the answer to a re-sent observation that was only late) is dropped.
    resend_ms: int = 5000

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> "SimConfig":
        """Parse and validate TASKS, EPISODES_PER_TASK, SEED, MAX_STEPS,
        IMAGE_SIZE, STOP_ON_SUCCESS, RENDER, RESULTS, TIMINGS, VIDEO_DIR, VIDEO_STRIDE, MEMORY_FRAMES, MUJOCO_GL,
        SHARD, PERTURB / PERTURB_STRENGTH / PERTURB_SEED, ACTION_NOISE / ACTION_NOISE_HOLD and RESEND_MS."""
        env = os.environ if env is None else env
        raw_tasks = env.get("TASKS", "").strip() or DEFAULT_TASKS
        tasks = tuple(t.strip() for t in raw_tasks.split(","))
        for task in tasks:
            if task not in INSTRUCTIONS:
                hint = ""
                if task.endswith("-v3") and task[:-3] in INSTRUCTIONS:
                    hint = f" (drop the -v3 suffix: {task[:-3]!r})"
                raise ConfigError(
                    f"TASKS={raw_tasks!r}: unknown task {task!r}{hint}; expected a "
                    "comma list of Meta-World v3 task names without '-v3', e.g. "
                    f"{DEFAULT_TASKS!r}"
                )
        if len(set(tasks)) != len(tasks):
            raise ConfigError(f"TASKS={raw_tasks!r}: expected each task at most once")
        episodes = _int_var(env, "EPISODES_PER_TASK", 10, 1)
        if episodes * len(tasks) > SEED_STRIDE:
            raise ConfigError(
                f"EPISODES_PER_TASK={episodes}: expected at most "
                f"{SEED_STRIDE // len(tasks)} for {len(tasks)} tasks "
                f"(at most {SEED_STRIDE} episodes per run keep seeds distinct)"
            )
        render = _flag_var(env, "RENDER", True)
        gl = env.get("MUJOCO_GL", "").strip().lower() or "egl"
        if gl not in GL_BACKENDS and not (gl == "disable" and not render):
            raise ConfigError(
                f"MUJOCO_GL={env['MUJOCO_GL']!r}: expected one of {', '.join(GL_BACKENDS)}"
                + ("" if render else " or disable")
            )
        raw_shard = env.get("SHARD", "").strip() or "0/1"
        try:
            si, sn = (int(x) for x in raw_shard.split("/"))
        except ValueError:
            si, sn = -1, 0
        if not (sn >= 1 and 0 <= si < sn):
            raise ConfigError(f"SHARD={raw_shard!r}: expected i/n with 0 <= i < n, e.g. 0/2")
        if si >= episodes * len(tasks):
            raise ConfigError(
                f"SHARD={raw_shard!r}: shard {si} has no episode of the {episodes * len(tasks)} in the run"
            )
        raw_noise = env.get("ACTION_NOISE_TASKS", "").strip()
        noise_tasks = tuple(t.strip() for t in raw_noise.split(",") if t.strip())
        for task in noise_tasks:
            if task not in tasks:
                raise ConfigError(
                    f"ACTION_NOISE_TASKS={raw_noise!r}: {task!r} is not one of TASKS ({', '.join(tasks)})"
                )
        video_dir = env.get("VIDEO_DIR", "").strip()
        if video_dir and not render:
            raise ConfigError(f"VIDEO_DIR={video_dir!r}: videos need RENDER=1 (the camera images)")
        memory_frames = env.get("MEMORY_FRAMES", "").strip()
        if memory_frames and not (Path(memory_frames) / "meta" / "info.json").is_file():
            raise ConfigError(
                f"MEMORY_FRAMES={memory_frames!r}: expected the LeRobot dataset directory the memory bank was "
                "built from (it has no meta/info.json), or empty"
            )
        try:
            perturb = PerturbConfig.from_env(env)
            action_noise = number_var(env, "ACTION_NOISE", 0.0, float, 0.0, 2.0, "a number in [0, 2]")
        except PerturbError as exc:
            raise ConfigError(str(exc)) from None
        return cls(
            perturb=perturb,
            shard=(si, sn),
            tasks=tasks,
            episodes_per_task=episodes,
            seed=_int_var(env, "SEED", 0, 0, 2**31 // SEED_STRIDE - 1),
            max_steps=_int_var(env, "MAX_STEPS", 200, 1, MAX_PATH_LENGTH),
            image_size=_int_var(env, "IMAGE_SIZE", 128, 16, 1024),
            stop_on_success=_flag_var(env, "STOP_ON_SUCCESS", True),
            render=render,
            results=env.get("RESULTS", "").strip(),
            timings=env.get("TIMINGS", "").strip(),
            video_dir=video_dir,
            video_stride=_int_var(env, "VIDEO_STRIDE", 1, 1, MAX_PATH_LENGTH),
            memory_frames=memory_frames,
            future_panel=_flag_var(env, "FUTURE_PANEL", False),
            mujoco_gl=gl,
            action_noise=action_noise,
            action_noise_hold=_int_var(env, "ACTION_NOISE_HOLD", 10, 1, MAX_PATH_LENGTH),
            action_noise_tasks=noise_tasks,
            resend_ms=_int_var(env, "RESEND_MS", 5000, 0, 3_600_000),
        )

    @property
    def num_episodes(self) -> int:
        """Episodes in the whole run."""
        return self.episodes_per_task * len(self.tasks)

    @property
    def shard_episodes(self) -> list[int]:
        """The global episode indices this process runs, in order."""
        i, n = self.shard
        return list(range(i, self.num_episodes, n))

    def episode_seed(self, episode: int) -> int:
        """Environment seed of global episode index `episode`."""
        return self.seed * SEED_STRIDE + episode

    def episode_task(self, episode: int) -> tuple[int, str]:
        """(task_index, task) of global episode index `episode`."""
        ti = episode // self.episodes_per_task
        return ti, self.tasks[ti]


_GL_PROBE = """
import mujoco
try:
    ctx = mujoco.GLContext(16, 16)
    ctx.make_current()
    ctx.free()
except Exception as exc:
    print(f"{type(exc).__name__}: {exc}")
    raise SystemExit(1)
"""


def configure_gl(config: SimConfig) -> str:
    """Set MUJOCO_GL before mujoco is imported; fall back from EGL to OSMesa.

    With RENDER=0 no backend is loaded (MUJOCO_GL=disable unless set). EGL is
    probed in a child process (about 0.3 s) because mujoco binds its GL
    backend at import time. Returns the backend in use.
    """
    if "mujoco" in sys.modules:
        bound = getattr(sys.modules.get("mujoco.gl_context"), "_MUJOCO_GL", "")
        if config.render and bound not in (config.mujoco_gl, "osmesa"):
            raise RuntimeError(
                f"mujoco was imported with MUJOCO_GL={bound!r} before the simulator "
                f"could set {config.mujoco_gl!r}; call configure_gl() before importing "
                "mujoco or metaworld"
            )
        return bound
    if not config.render:  # no GL needed: don't load any backend
        os.environ.setdefault("MUJOCO_GL", "disable")
        return os.environ["MUJOCO_GL"]
    backend = config.mujoco_gl
    os.environ["MUJOCO_GL"] = backend
    if backend != "egl":
        return backend
    egl_error = _probe_gl("egl")
    if egl_error is None:
        return backend
    osmesa_error = _probe_gl("osmesa")
    if osmesa_error is not None:
        raise RuntimeError(
            f"no headless GL backend works: EGL failed ({egl_error}), OSMesa failed "
            f"({osmesa_error}); install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 "
            "(EGL) or libosmesa6 (OSMesa), or set RENDER=0"
        )
    _log(f"EGL rendering failed ({egl_error}); falling back to MUJOCO_GL=osmesa")
    os.environ["MUJOCO_GL"] = "osmesa"
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    return "osmesa"


def _probe_gl(backend: str) -> str | None:
    """Try a GL context with `backend` in a child process; None if it works."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        probe = subprocess.run(
            [sys.executable, "-c", _GL_PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if probe.returncode == 0:
        return None
    lines = (
        probe.stdout.strip() or probe.stderr.strip() or "unknown error"
    ).splitlines()
    return lines[-1]


@dataclasses.dataclass
class StepResult:
    """Outcome of one env step."""

    success: bool  # info["success"] at this step
    first_success: bool  # first success step of the episode
    ended: bool  # the episode is over after this step
    reason: str = ""  # "success", "truncated" or "max_steps" when ended


class MetaWorldSim:
    """One Meta-World v3 environment per task, reseeded per episode.

    The initial state of episode e depends only on (task, SEED * 100000 + e):
    the env is built once per task with `gym.make(..., seed=)` (about 0.7 s,
    plus about 0.5 s for a renderer) and each episode reseeds the env's
    generator and samples a fresh initial configuration from it (about 10 ms).
    """

    def __init__(self, config: SimConfig):
        self.config = config
        self.gl_backend = configure_gl(config)
        import gymnasium  # noqa: F401  (after configure_gl: imports mujoco)
        import metaworld  # noqa: F401  (registers Meta-World/MT1)
        import mujoco

        self._gym = gymnasium
        self._mujoco = mujoco
        self._env: Any = None
        self._env_task: str | None = None
        self._renderer: Any = None
        self.episode = -1
        self.task_index = -1
        self.task = ""
        self.seed = -1
        self.t = 0
        self.succeeded = False
        # Meta-World's info["obj_to_target"]: the distance (m) its success test
        # thresholds (hand to goal for reach, object to goal for push and pick-place).
        self.distance = float("nan")
        self.min_distance = float("nan")
        self.obs = np.zeros(OBS_DIM)
        self._noise_rng = np.random.default_rng(0)
        self._noise = np.zeros(3)
        self.perturber = Perturber(config.perturb)

    # -- environment ---------------------------------------------------

    def _build_env(self, task: str, seed: int) -> None:
        self._close_env()
        env = self._gym.make(
            "Meta-World/MT1",
            env_name=f"{task}-v3",
            seed=seed,
            disable_env_checker=True,
        )
        env.reset()  # selects one of the benchmark's tasks (sets goal space)
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        self._env, self._env_task = env, task
        if self.config.render:
            model = env.unwrapped.model
            size = self.config.image_size
            model.vis.quality.shadowsize = 0
            model.vis.quality.offsamples = 0
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, size)
            self._renderer = self._mujoco.Renderer(model, size, size)

    def _close_env(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None
            self._env_task = None

    def close(self) -> None:
        """Release the renderer (EGL complains at exit otherwise) and env."""
        self._close_env()

    # -- episode API ---------------------------------------------------

    def reset(self, episode: int) -> np.ndarray:
        """Start global episode `episode`; returns the 39-d observation."""
        if not 0 <= episode < self.config.num_episodes:
            raise IndexError(f"episode {episode} outside 0..{self.config.num_episodes}")
        self.task_index, self.task = self.config.episode_task(episode)
        self.seed = self.config.episode_seed(episode)
        if self._env_task != self.task:
            self._build_env(self.task, self.seed)
        base = self._env.unwrapped
        base.seed(self.seed)
        base._freeze_rand_vec = False  # sample a new initial configuration ...
        base.seeded_rand_vec = True  # ... from the generator just seeded
        perturbed = self.perturber.config.active
        if perturbed:
            self.perturber.new_episode(self._env, self.seed)
            self.perturber.before_reset(self._env)
        obs, _ = self._env.reset()
        # Meta-World moves the goal site in the model after its last forward pass, so
        # without this the first frame of an episode drew the previous episode's goal
        # (and a fresh env drew another one: parallel generation was not reproducible).
        self._mujoco.mj_forward(base.model, base.data)
        if perturbed:
            self.perturber.after_reset(self._env)
        self.episode, self.t, self.succeeded = episode, 0, False
        self.distance = self.min_distance = float("nan")
        self._noise_rng = np.random.default_rng([self.seed, 7])
        self._noise = np.zeros(3)
        self.obs = np.asarray(obs, dtype=np.float64)
        return self.obs

    def step(self, action: np.ndarray) -> StepResult:
        """Apply one action (clipped to [-1, 1]) and advance t."""
        if self.t >= self.config.max_steps:
            raise RuntimeError(f"episode {self.episode} already reached MAX_STEPS")
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        noisy = not self.config.action_noise_tasks or self.task in self.config.action_noise_tasks
        if self.config.action_noise > 0.0 and noisy:
            if self.t % self.config.action_noise_hold == 0:
                self._noise = self._noise_rng.normal(0.0, self.config.action_noise, 3)
            action = action.copy()
            action[:3] = np.clip(action[:3] + self._noise, -1.0, 1.0)
        obs, _reward, terminated, truncated, info = self._env.step(action)
        self.obs = np.asarray(obs, dtype=np.float64)
        self.t += 1
        success = bool(info.get("success", 0.0))
        distance = info.get("obj_to_target")
        if distance is not None and np.isfinite(distance):
            self.distance = float(distance)
            self.min_distance = float(np.fmin(self.min_distance, self.distance))
        first = success and not self.succeeded
        self.succeeded = self.succeeded or success
        reason = ""
        if success and self.config.stop_on_success:
            reason = "success"
        elif terminated or truncated:
            reason = "truncated"
        elif self.t >= self.config.max_steps:
            reason = "max_steps"
        return StepResult(success, first, bool(reason), reason)

    def render(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 image of `camera`, right side up."""
        r = self._renderer
        r.update_scene(self._env.unwrapped.data, camera=camera)
        flags = r.scene.flags
        flags[self._mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[self._mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = r.render()
        if camera in FLIPPED_CAMERAS:
            image = image[::-1, ::-1]
        return self.perturber.image(np.ascontiguousarray(image))

    def instruction(self) -> str:
        """The current episode's instruction (a paraphrase under PERTURB=language)."""
        return self.perturber.instruction(self.task, INSTRUCTIONS[self.task])

    def observation(self) -> dict[str, np.ndarray]:
        """Observation group at the current step (images only with RENDER=1)."""
        out: dict[str, np.ndarray] = {}
        if self.config.render:
            for port, camera in CAMERAS.items():
                out[port] = self.render(camera)
        out["state"] = self.obs[:STATE_DIM].astype(np.float32)
        out["obs_full"] = self.obs.astype(np.float32)
        return out


def tensor_metadata(array: np.ndarray) -> dict[str, Any]:
    """dtype/shape metadata of a tensor (plus encoding for rgb8 images)."""
    meta: dict[str, Any] = {
        "dtype": str(array.dtype),
        "shape": [int(d) for d in array.shape],
    }
    if array.ndim == 3 and array.dtype == np.uint8 and array.shape[2] == 3:
        meta.update(
            encoding="rgb8", height=int(array.shape[0]), width=int(array.shape[1])
        )
    return meta


def parse_actions(
    port: str, value: pa.Array, metadata: Mapping[str, Any]
) -> np.ndarray:
    """Validate an `action` ([4]) or `action_chunk` ([K, 4]) message -> (K, 4)."""
    if not isinstance(value, pa.Array):
        raise InputError(
            f"input '{port}': expected a flat float32 arrow array, got {type(value).__name__}"
        )
    if not (pa.types.is_floating(value.type) or pa.types.is_integer(value.type)):
        raise InputError(
            f"input '{port}': expected a flat float32 array, got arrow type {value.type}"
        )
    if value.null_count:
        raise InputError(f"input '{port}': expected no nulls, got {value.null_count}")
    values = value.to_numpy(zero_copy_only=False).astype(np.float32)
    shape = metadata.get("shape")
    if shape is not None and not isinstance(shape, (list, tuple)):
        raise InputError(
            f"input '{port}': expected metadata shape as a list of ints, got {shape!r}"
        )
    if port == "action":
        if len(values) != ACTION_DIM:
            raise InputError(
                f"input 'action': expected {ACTION_DIM} values, got {len(values)}"
            )
        if shape is not None and list(shape) not in ([ACTION_DIM], [1, ACTION_DIM]):
            raise InputError(
                f"input 'action': expected metadata shape [4], got {shape}"
            )
        k = 1
    else:
        if shape is None:
            raise InputError(
                f"input 'action_chunk': expected metadata shape [K, 4], got none ({len(values)} values)"
            )
        dims = list(shape)
        if (
            len(dims) != 2
            or not all(isinstance(d, int) for d in dims)
            or dims[1] != ACTION_DIM
            or dims[0] < 1
        ):
            raise InputError(
                f"input 'action_chunk': expected metadata shape [K, 4] with K >= 1, got {shape}"
            )
        k = int(dims[0])
        if len(values) != k * ACTION_DIM:
            raise InputError(
                f"input 'action_chunk': expected {k}*4 = {k * ACTION_DIM} values for shape {dims}, "
                f"got {len(values)}"
            )
    if not np.all(np.isfinite(values)):
        bad = int(np.count_nonzero(~np.isfinite(values)))
        raise InputError(
            f"input '{port}': expected finite values, got {bad} NaN/inf of {len(values)}"
        )
    return values.reshape(k, ACTION_DIM)


Send = Callable[[str, pa.Array, dict], None]


class SimNode:
    """Episode sequencing and message emission around a `MetaWorldSim`."""

    def __init__(self, sim: MetaWorldSim, send: Send):
        self.sim = sim
        self.config = sim.config
        self.send = send
        self.finished = False
        self.results: list[dict[str, Any]] = []
        self._results_file = None
        self._stale_logged: set[Any] = set()
        self._episode_start = 0.0
        self._video: EpisodeVideo | None = None
        # The memory panel of the video: the dataset's frames, and the latest match shown.
        self._memory_frames: MemoryFrames | None = None
        self._memory: tuple[np.ndarray | None, str] | None = None
        # The pixel-future node's gate decisions of the running episode: (m_t, r_lat).
        self._gate: list[tuple[float, float]] = []
        if self.config.video_dir and self.config.memory_frames:
            try:
                self._memory_frames = MemoryFrames(self.config.memory_frames)
            except (MemoryFramesError, OSError) as exc:
                _log(f"error: {exc}; the videos have no memory panel")
        if self.config.results:
            path = Path(self.config.results)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._results_file = path.open("w", encoding="utf-8")
        # TIMINGS: per control step, the time from the observation's last
        # message leaving this node to the action for it arriving (the
        # policy's latency as the robot sees it; `unimpa bench step`).
        self._timings_file = None
        self._obs_sent: tuple[int, int, float] | None = None
        # The last observation's messages as sent (port, array, metadata), and when: what a
        # `tick` past RESEND_MS sends again. None while no action is awaited.
        self._last_sent: list[tuple[str, pa.Array, dict[str, Any]]] = []
        self._awaiting_since: float | None = None
        self.resent = 0
        self.stale_actions = 0
        if self.config.timings:
            path = Path(self.config.timings)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._timings_file = path.open("w", encoding="utf-8")

    def _meta(self, step: int | None = None, **extra: Any) -> dict[str, Any]:
        meta = {
            "episode": int(self.sim.episode),
            "step": int(self.sim.t if step is None else step),
            "task": self.sim.task,
            "task_index": int(self.sim.task_index),
        }
        meta.update(extra)
        return meta

    def _event(self, name: str, **extra: Any) -> None:
        self.send("episode", pa.array([name]), self._meta(event=name, **extra))

    def _emit_observation(self) -> None:
        obs = self.sim.observation()
        sent = []
        for port, array in obs.items():
            meta = self._meta(**tensor_metadata(array))
            message = pa.array(array.ravel())
            self.send(port, message, meta)
            sent.append((port, message, meta))
        self._add_video_frame(obs)
        self._obs_sent = (int(self.sim.episode), int(self.sim.t), time.perf_counter())
        self._last_sent = sent
        self._awaiting_since = time.monotonic()

    def on_tick(self, now: float | None = None) -> bool:
        """The timer: re-send the awaited observation once RESEND_MS has passed without its
        action (the same messages, not a new render: noise draws and the video stay as they
        were). Returns whether it re-sent."""
        if self.finished or self._awaiting_since is None or self.config.resend_ms <= 0:
            return False
        now = time.monotonic() if now is None else now
        waited = now - self._awaiting_since
        if waited * 1e3 < self.config.resend_ms:
            return False
        _log(
            f"warning: no action came for episode {self.sim.episode} step {self.sim.t} "
            f"in {waited * 1e3:.0f} ms (RESEND_MS={self.config.resend_ms}); sending its observation again"
        )
        # The instruction goes once per episode, at its reset: if that was the lost message,
        # nothing of the episode can be planned, so it goes again too.
        self.send("instruction", pa.array([self.sim.instruction()]), self._meta())
        for port, array, meta in self._last_sent:
            self.send(port, array, meta)
        self._awaiting_since = now
        self.resent += 1
        return True

    def _record_latency(self) -> None:
        if self._timings_file is None or self._obs_sent is None:
            return
        episode, step, sent = self._obs_sent
        self._obs_sent = None
        row = {"episode": episode, "step": step, "latency_ms": 1e3 * (time.perf_counter() - sent)}
        self._timings_file.write(json.dumps(row) + "\n")

    def _add_video_frame(self, obs: Mapping[str, np.ndarray], last: bool = False) -> None:
        if self._video is not None:
            self._video.add(int(self.sim.t), [obs[port] for port in CAMERAS if port in obs], last=last, memory=self._memory)

    def _reset(self, episode: int) -> None:
        self.sim.reset(episode)
        self._episode_start = time.perf_counter()
        if self.config.video_dir:
            self._video = EpisodeVideo(
                Path(self.config.video_dir),
                int(episode),
                self.sim.task,
                self.config.video_stride,
                memory_panel=self._memory_frames is not None,
                future_panel=self.config.future_panel,
            )
            self._memory = None
        self._gate = []
        self._event("reset", seed=int(self.sim.seed))
        self.send("instruction", pa.array([self.sim.instruction()]), self._meta())
        self._emit_observation()

    def start(self) -> None:
        """Reset to the first episode and emit its first observation."""
        self._reset(self.config.shard_episodes[0])

    def _finish_episode(self) -> None:
        sim = self.sim
        self._event("done", success=bool(sim.succeeded), steps=int(sim.t))
        row = {
            "task": sim.task,
            "task_index": sim.task_index,
            "episode": sim.episode,
            "seed": sim.seed,
            "success": bool(sim.succeeded),
            "steps": sim.t,
        }
        if np.isfinite(sim.distance):
            # How far a failure ended from success (Meta-World's thresholds: reach 5 cm,
            # push 5 cm, pick-place 7 cm), for `unimpa eval`'s per-task medians.
            row["final_distance"] = round(sim.distance, 4)
            row["min_distance"] = round(sim.min_distance, 4)
        if sim.perturber.config.active:
            row["perturb"] = sim.perturber.summary()
        if self._gate:
            # The trigger gate at this episode's plans (graphs/deploy/metaworld-future.yml).
            row["gate_plans"] = len(self._gate)
            row["gate_open"] = int(sum(m for m, _ in self._gate))
            row["r_lat_mean"] = round(float(np.mean([r for _, r in self._gate])), 5)
        self.results.append(row)
        if self._video is not None:
            # The state the episode ended in (no observation of it is sent).
            self._add_video_frame(sim.observation(), last=True)
            try:
                row["video"] = str(self._video.finish(bool(sim.succeeded)))
                if self._video.future_panel:
                    # How many gated predictions the panel shows (the pixel-future node's).
                    row["future_frames"] = len(self._video.futures)
            except OSError as exc:
                _log(f"error: cannot write the video of episode {sim.episode}: {exc}")
            self._video = None
        if self._results_file is not None:
            self._results_file.write(json.dumps(row) + "\n")
            self._results_file.flush()
        dt = time.perf_counter() - self._episode_start
        n_ok = sum(r["success"] for r in self.results)
        _log(
            f"episode {sim.episode + 1}/{self.config.num_episodes} {sim.task} "
            f"seed={sim.seed}: {'success' if sim.succeeded else 'failure'} in "
            f"{sim.t} steps ({dt:.1f} s, {sim.t / max(dt, 1e-9):.0f} steps/s; "
            f"{n_ok}/{len(self.results)} so far)"
        )
        following = [e for e in self.config.shard_episodes if e > sim.episode]
        if following:
            self._reset(following[0])
        else:
            self._event("end_of_run")
            self.finished = True

    def on_input(self, port: str, value: pa.Array, metadata: Mapping[str, Any]) -> None:
        """Handle one input message; bad messages are reported and dropped."""
        if self.finished:
            return
        if port == "memory":
            self._on_memory(metadata)
            return
        if port == "future":
            self._on_future(value, metadata)
            return
        if port == "gate":
            self._on_gate(value, metadata)
            return
        if port == "tick":
            self.on_tick()
            return
        if port not in ("action", "action_chunk"):
            _log(
                f"input '{port}': unknown port (expected action, action_chunk, memory, future, gate or tick), dropped"
            )
            return
        episode = metadata.get("episode")
        if episode is not None and episode != self.sim.episode:
            if episode not in self._stale_logged:
                self._stale_logged.add(episode)
                LOG.debug(
                    "ignoring '%s' for episode %s (current episode %d)",
                    port,
                    episode,
                    self.sim.episode,
                )
            return
        step = metadata.get("step")
        if isinstance(step, int) and not isinstance(step, bool) and step != self.sim.t:
            # The second answer to an observation sent twice (RESEND_MS), or one from
            # before it: this step was executed already.
            LOG.debug("ignoring '%s' for step %s (the sim is at step %d)", port, step, self.sim.t)
            self.stale_actions += 1
            return
        try:
            actions = parse_actions(port, value, metadata)
        except InputError as exc:
            _log(f"error: {exc}; message dropped")
            return
        self._awaiting_since = None
        self._record_latency()
        for action in actions:
            result = self.sim.step(action)
            if result.first_success:
                self._event("success")
            if result.ended:
                self._finish_episode()
                return
        self._emit_observation()

    def _on_memory(self, metadata: Mapping[str, Any]) -> None:
        """The action prior's answer for a plan: its best match becomes the video's memory
        panel from this step on (only its metadata is read)."""
        if self._memory_frames is None or self._video is None:
            return
        if metadata.get("episode") not in (None, self.sim.episode):
            return
        e, t, sim = (metadata.get(k) for k in ("match_episode", "match_t", "similarity"))
        if not (isinstance(e, int) and isinstance(t, int)):
            if "error" not in metadata:
                _log(f"error: input 'memory': expected integer match_episode/match_t metadata, got {e!r}/{t!r}; dropped")
            return
        label = f"memory ep{e} t{t}" + (f" {sim:.3f}" if isinstance(sim, (int, float)) else "")
        try:
            frame = self._memory_frames.frame(e, t)
        except Exception as exc:  # a damaged dataset file must not stop the episode
            _log(f"error: MEMORY_FRAMES: cannot read episode {e} frame {t} ({type(exc).__name__}: {exc}); panel left black")
            frame, label = None, label + " (unreadable)"
        else:
            if frame is None:
                label += " (not in MEMORY_FRAMES)"
        self._memory = (frame, label)

    def _on_future(self, value: pa.Array, metadata: Mapping[str, Any]) -> None:
        """The pixel-future node's predicted frame (RGB8, width/height metadata) made at plan
        step ``step`` for step ``target``: kept for the video's future panel."""
        if self._video is None or not self.config.future_panel:
            return
        if metadata.get("episode") != self.sim.episode:
            return  # a late prediction of an episode that is over
        made, target = metadata.get("step"), metadata.get("target")
        w, h = metadata.get("width"), metadata.get("height")
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in (made, target, w, h)):
            _log(f"error: input 'future': expected integer step/target/width/height metadata, got "
                 f"{made!r}/{target!r}/{w!r}/{h!r}; dropped")
            return
        if metadata.get("encoding", "rgb8") != "rgb8" or not 0 < w <= 1024 or not 0 < h <= 1024:
            _log(f"error: input 'future': expected an rgb8 image of at most 1024 px, got "
                 f"{metadata.get('encoding')!r} {w}x{h}; dropped")
            return
        try:
            pixels = value.to_numpy(zero_copy_only=False)
        except (pa.ArrowInvalid, TypeError) as exc:
            _log(f"error: input 'future': not a flat array ({exc}); dropped")
            return
        if pixels.dtype != np.uint8 or pixels.size != w * h * 3:
            _log(f"error: input 'future': {pixels.size} {pixels.dtype} values, expected {w}x{h}x3 uint8; dropped")
            return
        parts = []
        for key, name in (("r_lat", "r"), ("best_sim", "sim")):
            x = metadata.get(key)
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                parts.append(f"{name} {x:.3f}")
        self._video.add_future(made, target, pixels.reshape(h, w, 3), " ".join(parts))

    def _on_gate(self, value: pa.Array, metadata: Mapping[str, Any]) -> None:
        """The pixel-future node's gate decision for a plan (m_t, metadata r_lat): counted
        per episode for the results row (``gate_plans``, ``gate_open``, ``r_lat_mean``)."""
        if metadata.get("episode") != self.sim.episode:
            return
        r = metadata.get("r_lat")
        try:
            m = float(value.to_numpy(zero_copy_only=False)[0])
        except (pa.ArrowInvalid, TypeError, IndexError) as exc:
            _log(f"error: input 'gate': expected one float32 value ({exc}); dropped")
            return
        if not isinstance(r, (int, float)) or isinstance(r, bool) or not np.isfinite(r) or m not in (0.0, 1.0):
            _log(f"error: input 'gate': expected m_t in {{0, 1}} and a finite r_lat, got {m!r} / {r!r}; dropped")
            return
        self._gate.append((m, float(r)))

    def close(self) -> None:
        """Close the results file and the simulator."""
        if self._results_file is not None:
            self._results_file.close()
            self._results_file = None
        if self._timings_file is not None:
            self._timings_file.close()
            self._timings_file = None
        self.sim.close()


def main() -> int:
    """dora entry point."""
    try:
        config = SimConfig.from_env()
    except ConfigError as exc:
        _log(f"configuration error: {exc}")
        return 2
    from dora import Node

    sim = MetaWorldSim(config)
    node = Node()
    runner = SimNode(sim, node.send_output)
    render = f"{config.image_size} px, {sim.gl_backend}" if config.render else "off"
    _log(
        f"{config.num_episodes} episodes over {','.join(config.tasks)} "
        f"(SEED={config.seed}, MAX_STEPS={config.max_steps}, render {render})"
    )
    try:
        runner.start()
        for event in node:
            kind = event["type"]
            if kind == "INPUT":
                metadata = event.get("metadata") or {}
                runner.on_input(event["id"], event["value"], metadata)
                if runner.finished:
                    break
            elif kind == "STOP":
                break
            elif kind == "ERROR":
                _log(f"dora error event: {event.get('error', event)}")
        if not runner.finished:
            _log(f"stopped before the end of the run (in episode {sim.episode})")
        n_ok = sum(r["success"] for r in runner.results)
        _log(
            f"finished {len(runner.results)} episodes, {n_ok} successes "
            f"({runner.resent} observations sent again, {runner.stale_actions} late actions dropped)"
        )
    finally:
        runner.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
