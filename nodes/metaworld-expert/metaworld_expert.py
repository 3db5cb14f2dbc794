"""Meta-World v3 scripted expert as a dora node.

Input `obs_full` (float32 [39], metadata `task`, `episode`, `step`) ->
output `action` (float32 [4] in [-1, 1]) from
`metaworld.policies.ENV_POLICY_MAP[task + "-v3"]`, with `episode` and `step`
copied from the observation. Bad inputs are reported on stderr and dropped.
"""

from __future__ import annotations

import os
import sys
import warnings
from typing import Any, Mapping

import numpy as np
import pyarrow as pa

NODE_NAME = "metaworld-expert"
OBS_DIM = 39
ACTION_DIM = 4

# The expert never renders: keep mujoco from loading any GL backend.
os.environ.setdefault("MUJOCO_GL", "disable")
# The policies warn once about gains above 1; actions are clipped anyway.
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")


class InputError(ValueError):
    """An input message does not match its port's contract."""


def _log(message: str) -> None:
    print(f"[{NODE_NAME}] {message}", file=sys.stderr, flush=True)


class Expert:
    """One cached scripted policy per task."""

    def __init__(self) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self._policy_map = ENV_POLICY_MAP
        self._policies: dict[str, Any] = {}

    def policy(self, task: Any) -> Any:
        """Policy object of `task` (a task name without "-v3")."""
        if not isinstance(task, str) or not task:
            raise InputError(
                f"input 'obs_full': expected metadata 'task' (str, e.g. 'reach'), got {task!r}"
            )
        if task not in self._policies:
            name = task if task.endswith("-v3") else f"{task}-v3"
            if name not in self._policy_map:
                raise InputError(
                    f"input 'obs_full': metadata task {task!r} has no scripted expert "
                    "(expected a Meta-World v3 task name such as 'pick-place')"
                )
            self._policies[task] = self._policy_map[name]()
        return self._policies[task]

    def act(self, value: pa.Array, metadata: Mapping[str, Any]) -> np.ndarray:
        """Validate one `obs_full` message and return the clipped action."""
        if not isinstance(value, pa.Array) or not pa.types.is_floating(value.type):
            got = value.type if isinstance(value, pa.Array) else type(value).__name__
            raise InputError(
                f"input 'obs_full': expected a flat float32 array, got {got}"
            )
        if len(value) != OBS_DIM or value.null_count:
            raise InputError(
                f"input 'obs_full': expected {OBS_DIM} non-null values, got {len(value)} "
                f"({value.null_count} null)"
            )
        obs = value.to_numpy(zero_copy_only=False).astype(np.float64)
        if not np.all(np.isfinite(obs)):
            raise InputError("input 'obs_full': expected finite values, got NaN/inf")
        policy = self.policy(metadata.get("task"))
        action = np.asarray(policy.get_action(obs), dtype=np.float64)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def action_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Output metadata: episode/step copied, plus dtype and shape."""
    out: dict[str, Any] = {"dtype": "float32", "shape": [ACTION_DIM]}
    for key in ("episode", "step"):
        if key in metadata:
            out[key] = metadata[key]
    return out


def main() -> int:
    """dora entry point."""
    from dora import Node

    expert = Expert()
    node = Node()
    for event in node:
        if event["type"] == "STOP":
            break
        if event["type"] != "INPUT":
            continue
        if event["id"] != "obs_full":
            _log(f"input '{event['id']}': unknown port (expected obs_full), dropped")
            continue
        metadata = event.get("metadata") or {}
        try:
            action = expert.act(event["value"], metadata)
        except InputError as exc:
            _log(f"error: {exc}; message dropped")
            continue
        node.send_output("action", pa.array(action), action_metadata(metadata))
    return 0


if __name__ == "__main__":
    sys.exit(main())
