"""Videos of a policy: offscreen MuJoCo rendering (EGL or OSMesa), written as an MP4 and a small GIF.

The episodes are `evaluation.evaluate`'s own (one call per episode, episode i seeded `seed + i`, as
the i-th env of an N-episode evaluation), so a video shows exactly the episodes that an evaluation
with the same seed scores, and its returns are that evaluation's.

The MP4 keeps every frame at the env's own rate (`render_fps`, 125 for Hopper-v5: real time); the GIF,
for reports, keeps about GIF_FPS frames a second, GIF_WIDTH pixels wide. Writers: imageio's FFMPEG
plugin (the ffmpeg binary of imageio-ffmpeg) and its pillow plugin.
"""

from __future__ import annotations

import gc
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import CombouError
from .evaluation import evaluate
from .nets import TanhGaussianActor

GL_PACKAGES = {"egl": "libegl1", "osmesa": "libosmesa6"}  # Debian/Ubuntu package of each backend's library
GIF_FPS = 10
GIF_WIDTH = 160

_working: set[str] = set()  # backends probed successfully in this process


class GLUnavailable(CombouError):
    """No offscreen OpenGL context can be made: a system package is missing."""


def require_gl() -> str:
    """The offscreen backend (MUJOCO_GL, egl unless set), after making one context with it; raises
    GLUnavailable naming the system package to install."""
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's INFO line about OpenGL_accelerate
    backend = os.environ.setdefault("MUJOCO_GL", "egl").strip().lower()
    if backend not in GL_PACKAGES:
        raise GLUnavailable(f"MUJOCO_GL={backend} cannot render offscreen: use MUJOCO_GL=egl (Debian/Ubuntu "
                            f"package libegl1) or MUJOCO_GL=osmesa (libosmesa6)")
    if backend in _working:
        return backend
    problem = _probe(backend)
    if problem:
        pkg = GL_PACKAGES[backend]
        other = " (or try MUJOCO_GL=egl with libegl1)" if backend != "egl" else ""
        raise GLUnavailable(f"offscreen rendering with MUJOCO_GL={backend} failed ({problem}): install the "
                            f"Debian/Ubuntu package {pkg} (apt-get install {pkg}){other}")
    _working.add(backend)
    return backend


def _probe(backend: str) -> Optional[str]:
    """Make and free a tiny context; None if it worked, else a short reason."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None  # a half-made context complains from its __del__ on stderr
    try:
        try:
            ctx = importlib.import_module(f"mujoco.{backend}").GLContext(16, 16)
            ctx.make_current()
            ctx.free()
            return None
        except Exception as e:  # noqa: BLE001 - ImportError, OpenGL's errors, RuntimeError: all mean "no context"
            first = (str(e).splitlines() or [""])[0].split(". ")[0]
            return f"{type(e).__name__}: {first[:120]}"
    finally:
        gc.collect()
        sys.unraisablehook = hook


def video_name(seed: int, episodes: int) -> str:
    """The stem shared by a video's MP4 and GIF (and their MLflow artifact names)."""
    return f"policy-seed{seed}-ep{episodes}"


def render_policy(actor: TanhGaussianActor, env_id: str, episodes: int, seed: int, mp4: Path, gif: Path,
                  deterministic: bool = True) -> dict:
    """Roll out `episodes` episodes and write `mp4` and `gif` (each complete or absent: written under a
    temporary name, then renamed). Returns what was rendered: frames, frame size, fps, per-episode
    returns, lengths and normalized scores."""
    import gymnasium as gym
    import imageio.v2 as imageio
    import imageio.v3 as iio
    from PIL import Image

    require_gl()
    probe = gym.make(env_id)
    fps = int(probe.metadata.get("render_fps") or 30)
    probe.close()
    stride = max(1, round(fps / GIF_FPS))
    mp4, gif = Path(mp4), Path(gif)
    mp4.parent.mkdir(parents=True, exist_ok=True)
    gif.parent.mkdir(parents=True, exist_ok=True)
    tmp_mp4 = mp4.with_name(f".{mp4.stem}.partial.mp4")
    tmp_gif = gif.with_name(f".{gif.stem}.partial.gif")
    state = {"writer": None, "frames": 0, "size": None, "in_episode": 0}
    small: list[np.ndarray] = []

    def on_frame(_: int, rgb: np.ndarray) -> None:
        if state["writer"] is None:
            state["size"] = rgb.shape[:2]
            state["writer"] = imageio.get_writer(tmp_mp4, format="FFMPEG", fps=fps, codec="libx264",
                                                 macro_block_size=16)
        state["writer"].append_data(rgb)
        if state["in_episode"] % stride == 0:
            h, w = rgb.shape[:2]
            small.append(np.asarray(Image.fromarray(rgb).resize((GIF_WIDTH, max(1, round(h * GIF_WIDTH / w))),
                                                                Image.Resampling.BOX)))
        state["frames"] += 1
        state["in_episode"] += 1

    per_episode = []
    try:
        for i in range(episodes):
            state["in_episode"] = 0
            per_episode.append(evaluate(actor, env_id, 1, seed + i, deterministic=deterministic, on_frame=on_frame))
        state["writer"].close()
        iio.imwrite(tmp_gif, np.stack(small), extension=".gif", duration=round(1000 * stride / fps), loop=0)
        os.replace(tmp_mp4, mp4)
        os.replace(tmp_gif, gif)
    except BaseException:
        if state["writer"] is not None and not state["writer"].closed:
            state["writer"].close()
        tmp_mp4.unlink(missing_ok=True)
        tmp_gif.unlink(missing_ok=True)
        raise
    out = {"episodes": episodes, "seed": seed, "fps": fps, "frames": state["frames"],
           "height": int(state["size"][0]), "width": int(state["size"][1]), "gif_frames": len(small),
           "gif_fps": fps / stride, "returns": [e["eval/return"] for e in per_episode],
           "lengths": [int(e["eval/length"]) for e in per_episode]}
    if all("eval/normalized_score" in e for e in per_episode):
        out["normalized_scores"] = [e["eval/normalized_score"] for e in per_episode]
    return out
