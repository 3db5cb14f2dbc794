"""Robot-side client of unimpa's iceoryx2 bridge (PyPI `iceoryx2` 0.10).

ctypes mirrors of the bridge's fixed-size payloads (`iceoryx2-bridge --layout`
prints the Rust layout; `check_layout` compares) and `PolicyLink`, which
writes camera frames straight into the loaned shared-memory sample:

    link = PolicyLink("unimpa")
    link.wait_for_policy()
    link.send_step(episode, step, [main_rgb, wrist_rgb], state, instruction)
    cmd = link.wait_command(episode, step)      # Command(action, hold)
    ...
    link.send_done(episode, step, success); link.send_end()
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import iceoryx2 as iox2

MAX_VIEW_BYTES = 256 * 256 * 3
MAX_VIEWS = 2
MAX_STATE = 32
MAX_INSTRUCTION = 256
MAX_ACTION = 32
KIND_STEP, KIND_DONE, KIND_END = 0, 1, 2


class Observation(ctypes.Structure):
    """`unimpa::Observation`: robot -> policy on `{service}/observation`."""

    _fields_ = [
        ("episode", ctypes.c_uint64),
        ("step", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("success", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("views", ctypes.c_uint32),
        ("state_dim", ctypes.c_uint32),
        ("instruction_len", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("state", ctypes.c_float * MAX_STATE),
        ("instruction", ctypes.c_uint8 * MAX_INSTRUCTION),
        ("images", (ctypes.c_uint8 * MAX_VIEW_BYTES) * MAX_VIEWS),
    ]

    @staticmethod
    def type_name() -> str:
        return "unimpa::Observation"


class ActionCommand(ctypes.Structure):
    """`unimpa::ActionCommand`: policy -> robot on `{service}/action`."""

    _fields_ = [
        ("episode", ctypes.c_uint64),
        ("step", ctypes.c_uint64),
        ("hold", ctypes.c_uint32),
        ("dim", ctypes.c_uint32),
        ("action", ctypes.c_float * MAX_ACTION),
    ]

    @staticmethod
    def type_name() -> str:
        return "unimpa::ActionCommand"


def layout() -> dict[str, Any]:
    """This module's layout in the format of `iceoryx2-bridge --layout`."""

    def one(t: type[ctypes.Structure]) -> dict[str, Any]:
        return {
            "type_name": t.type_name(),
            "size": ctypes.sizeof(t),
            "align": ctypes.alignment(t),
            "fields": {name: getattr(t, name).offset for name, _ in t._fields_},
        }

    return {"Observation": one(Observation), "ActionCommand": one(ActionCommand)}


def check_layout(rust: dict[str, Any]) -> None:
    """Raises ValueError naming the first difference from the Rust layout."""
    mine = layout()
    for t, spec in mine.items():
        theirs = rust.get(t)
        if theirs is None:
            raise ValueError(f"the bridge has no payload type {t}")
        for key in ("type_name", "size", "align"):
            if theirs[key] != spec[key]:
                raise ValueError(f"{t}.{key}: bridge {theirs[key]!r}, Python {spec[key]!r}")
        if theirs["fields"] != spec["fields"]:
            raise ValueError(f"{t} field offsets: bridge {theirs['fields']}, Python {spec['fields']}")


@dataclass
class Command:
    action: np.ndarray
    hold: bool


class PolicyLink:
    """The robot's end of the bridge: publishes observations, receives commands."""

    def __init__(self, service: str = "unimpa"):
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        self._obs_service = (
            self.node.service_builder(iox2.ServiceName.new(f"{service}/observation"))
            .publish_subscribe(Observation)
            .open_or_create()
        )
        self._act_service = (
            self.node.service_builder(iox2.ServiceName.new(f"{service}/action"))
            .publish_subscribe(ActionCommand)
            .open_or_create()
        )
        # Subscribe first, so no command for our first observation is missed.
        self._commands = self._act_service.subscriber_builder().create()
        self._observations = self._obs_service.publisher_builder().create()

    def wait_for_policy(self, timeout_s: float = 120.0) -> None:
        """Blocks until the bridge's ports are up (it subscribes and publishes)."""
        t0 = time.monotonic()
        while True:
            subs = self._obs_service.dynamic_config.number_of_subscribers
            pubs = self._act_service.dynamic_config.number_of_publishers
            if subs >= 1 and pubs >= 1:
                self._observations.update_connections()
                return
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"no policy on the bridge after {timeout_s} s (subscribers {subs}, publishers {pubs})")
            time.sleep(0.05)

    def _send(self, fill) -> None:
        sample = self._observations.loan_uninit()
        ptr = sample.payload()
        ctypes.memset(ptr, 0, Observation.images.offset)  # header, state and instruction
        fill(ptr.contents, ctypes.addressof(ptr.contents))
        sample.assume_init().send()

    def send_step(
        self, episode: int, step: int, views: Sequence[np.ndarray], state: np.ndarray, instruction: str = ""
    ) -> None:
        """One control step: rgb8 views of equal size [H, W, 3], state in raw units."""
        if not 1 <= len(views) <= MAX_VIEWS:
            raise ValueError(f"{len(views)} views: expected 1 or {MAX_VIEWS}")
        h, w = views[0].shape[:2]
        for v in views:
            if v.shape != (h, w, 3) or v.dtype != np.uint8 or v.nbytes > MAX_VIEW_BYTES:
                raise ValueError(f"view {v.shape} {v.dtype}: expected uint8 [{h}, {w}, 3], at most 256x256")
        state = np.ascontiguousarray(state, np.float32).ravel()
        if state.size > MAX_STATE:
            raise ValueError(f"state of {state.size}: at most {MAX_STATE}")
        text = instruction.encode("utf-8")
        if len(text) > MAX_INSTRUCTION:
            raise ValueError(f"instruction of {len(text)} bytes: at most {MAX_INSTRUCTION}")

        def fill(o: Observation, base: int) -> None:
            o.episode, o.step, o.kind = episode, step, KIND_STEP
            o.width, o.height, o.views = w, h, len(views)
            o.state_dim = state.size
            ctypes.memmove(base + Observation.state.offset, state.ctypes.data, state.nbytes)
            o.instruction_len = len(text)
            ctypes.memmove(base + Observation.instruction.offset, text, len(text))
            for i, v in enumerate(views):
                v = np.ascontiguousarray(v)
                ctypes.memmove(base + Observation.images.offset + i * MAX_VIEW_BYTES, v.ctypes.data, v.nbytes)

        self._send(fill)

    def send_done(self, episode: int, step: int, success: bool) -> None:
        def fill(o: Observation, _base: int) -> None:
            o.episode, o.step, o.kind, o.success = episode, step, KIND_DONE, int(bool(success))

        self._send(fill)

    def send_end(self) -> None:
        def fill(o: Observation, _base: int) -> None:
            o.kind = KIND_END

        self._send(fill)

    def wait_command(self, episode: int, step: int, timeout_s: float = 10.0) -> Command:
        """The command answering (episode, step); commands for earlier steps are skipped."""
        t0 = time.monotonic()
        while True:
            sample = self._commands.receive()
            if sample is not None:
                c = sample.payload().contents
                key, dim = (c.episode, c.step), c.dim
                action = np.ctypeslib.as_array(c.action)[: min(dim, MAX_ACTION)].copy()
                hold = bool(c.hold)
                sample.delete()
                if key == (episode, step):
                    if not np.isfinite(action).all():
                        raise ValueError(f"non-finite command for step {step}: {action}")
                    return Command(action, hold)
                continue
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"no command for episode {episode} step {step} within {timeout_s} s")
            time.sleep(0.0002)

    def close(self) -> None:
        self._observations.delete()
        self._commands.delete()
