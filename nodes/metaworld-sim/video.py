"""Rollout videos of the sim node (``VIDEO_DIR``; ``unimpa eval --video DIR``).

One animated GIF per episode: the two cameras side by side (corner4 | gripper,
as the policy sees them), under a caption bar with the task, the episode, the
step and, on the last frame, the outcome. Frame k is the observation at step k
(the first is the reset, the last the state the episode ended in), so an
episode of T steps has T + 1 frames; with ``VIDEO_STRIDE`` k only the steps that
are multiples of k, and the last, are kept (frame k plays k steps). Written with Pillow (already a dependency
of the node); GIF is palette-based, so colours are quantised per frame.

With ``memory_panel`` (the sim's ``MEMORY_FRAMES``) a third panel, the size of the first
view, shows the dataset frame of the memory's latest best match with its bank episode,
frame and similarity written on it (black until the first plan's match arrives).

With ``future_panel`` (the sim's ``FUTURE_PANEL``, fed by the ``pixel-future`` node) one more
panel shows the pixel head's predicted frame: a prediction made at plan step t for step
t + Delta (sent only when the trigger gate opened) is shown on the frames from t + Delta on, next
to the frame that came, until the next prediction's target; its made/target steps, r_lat and the
memory's best similarity are written on it. Predictions arrive while the episode runs; the panel
is filled in when the episode ends, so one that arrives late is still shown where it belongs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Caption bar height in pixels above the views.
BAR = 14
# Playback: 40 ms per frame (25 fps); Meta-World's control step is 12.5 ms of sim time.
FRAME_MS = 40


def episode_file(directory: Path, episode: int, task: str, success: bool) -> Path:
    return directory / f"ep{episode:04d}-{task}-{'success' if success else 'failure'}.gif"


class EpisodeVideo:
    """Frames of one episode, written by ``finish``."""

    def __init__(
        self,
        directory: Path,
        episode: int,
        task: str,
        stride: int = 1,
        memory_panel: bool = False,
        future_panel: bool = False,
    ):
        self.stride = max(1, stride)
        self.memory_panel = memory_panel
        self.future_panel = future_panel
        # Per kept frame, with the future panel on: its x in the row.
        self.future_x: list[int] = []
        # target step -> (predicted frame, label), as the pixel-future node sent them.
        self.futures: dict[int, tuple[np.ndarray, str]] = {}
        # Per kept frame: (x of the memory panel, its label), with the panel on.
        self.labels: list[tuple[int, str]] = []
        self.directory = directory
        self.episode = episode
        self.task = task
        self.frames: list[np.ndarray] = []
        self.steps: list[int] = []

    def add(
        self,
        step: int,
        views: list[np.ndarray],
        last: bool = False,
        memory: tuple[np.ndarray | None, str] | None = None,
    ) -> None:
        """One observation: the camera images (HxWx3 uint8), placed left to right, then
        (with the memory panel on) ``memory``'s frame and label.
        Kept when ``step`` is a multiple of the stride, or it is the ``last``."""
        if step % self.stride and not last:
            return
        if last and self.steps and self.steps[-1] == step:
            return
        if self.memory_panel:
            image, label = memory if memory is not None else (None, "memory: no match yet")
            self.labels.append((sum(v.shape[1] for v in views), label))
            views = [*views, _fit(image, views[0].shape[:2])]
        if self.future_panel:
            self.future_x.append(sum(v.shape[1] for v in views))
            views = [*views, np.zeros_like(views[0])]
        h = max(v.shape[0] for v in views)
        row = np.zeros((h, sum(v.shape[1] for v in views), 3), np.uint8)
        x = 0
        for v in views:
            row[: v.shape[0], x : x + v.shape[1]] = v
            x += v.shape[1]
        self.frames.append(row)
        self.steps.append(step)

    def add_future(self, made: int, target: int, image: np.ndarray, label: str = "") -> None:
        """A predicted frame (HxWx3 uint8) for step ``target``, made at plan step ``made``."""
        self.futures[int(target)] = (image, f"pred t{made}->t{target}" + (f"\n{label}" if label else ""))

    def _future_at(self, step: int) -> tuple[np.ndarray | None, str]:
        """The prediction shown at ``step``: the one with the latest target <= step."""
        shown = [t for t in self.futures if t <= step]
        if not shown:
            return None, "future: no gated prediction yet"
        image, label = self.futures[max(shown)]
        return image, label

    def finish(self, success: bool) -> Path | None:
        """Writes the GIF (captioned frames); None when no frame was added."""
        if not self.frames:
            return None
        from PIL import Image, ImageDraw

        self.directory.mkdir(parents=True, exist_ok=True)
        images = []
        last = len(self.frames) - 1
        for i, (frame, step) in enumerate(zip(self.frames, self.steps)):
            future_label = None
            if self.future_panel:
                image, future_label = self._future_at(step)
                if image is not None:
                    x = self.future_x[i]
                    ph, pw = frame.shape[0], frame.shape[1] - x
                    frame = frame.copy()
                    frame[:ph, x : x + pw] = _fit(image, (ph, pw))
            h, w = frame.shape[:2]
            canvas = Image.new("RGB", (w, h + BAR), (24, 24, 24))
            canvas.paste(Image.fromarray(frame), (0, BAR))
            text = f"{self.task} ep {self.episode} step {step}"
            colour = (230, 230, 230)
            if i == last:
                text += " SUCCESS" if success else " FAILURE"
                colour = (90, 220, 90) if success else (240, 90, 90)
            draw = ImageDraw.Draw(canvas)
            draw.text((3, 2), text, fill=colour)
            if self.memory_panel:
                x, label = self.labels[i]
                draw.text((x + 2, BAR + 2), label, fill=(250, 220, 80))
            if future_label is not None:
                draw.text((self.future_x[i] + 2, BAR + 2), future_label, fill=(120, 220, 250))
            images.append(canvas)
        path = episode_file(self.directory, self.episode, self.task, success)
        tmp = path.with_suffix(".partial")
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=FRAME_MS * self.stride, loop=0)
        tmp.replace(path)
        return path


def _fit(image: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray:
    """``image`` resized to ``hw`` (black when None)."""
    if image is None:
        return np.zeros((*hw, 3), np.uint8)
    if image.shape[:2] == hw:
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((hw[1], hw[0])))
