"""Offscreen rendering cost: seconds per frame of Hopper-v5 (480x480, MUJOCO_GL=egl by default),
for a plain env.render() and for the whole video path (`combou_core.video.render_policy`: the
evaluation's rollout, the MP4 and the GIF), so the render stage's cost can be read off an episode
length (an episode of length L is L + 1 frames).

Usage: OMP_NUM_THREADS=1 .venv/bin/python bench/render.py [--frames 60]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60, help="frames of the plain render loop")
    args = ap.parse_args()

    import gymnasium as gym
    import numpy as np
    import torch

    from bench.benchlib import load_note
    from combou_core.envs import env_spec
    from combou_core.nets import TanhGaussianActor
    from combou_core.video import render_policy, require_gl

    backend = require_gl()
    env = gym.make("Hopper-v5", render_mode="rgb_array")
    env.reset(seed=0)
    t0 = time.perf_counter()
    shape = env.render().shape
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.frames):
        env.step(np.zeros(3))
        env.render()
    plain = (time.perf_counter() - t0) / args.frames
    env.close()

    spec = env_spec("Hopper-v5")
    torch.manual_seed(0)
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, (32, 32), spec.action_low, spec.action_high).eval()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        info = render_policy(actor, "Hopper-v5", 1, 0, Path(d) / "v.mp4", Path(d) / "v.gif")
        whole = time.perf_counter() - t0
    out = {"backend": backend, "frame": list(shape), "first_frame_s": round(first, 3),
           "render_s_per_frame": round(plain, 4), "video_frames": info["frames"], "video_s": round(whole, 2),
           "video_s_per_frame": round(whole / info["frames"], 4), "load": load_note()}
    print(f"MUJOCO_GL={backend}, {shape[1]}x{shape[0]}: first frame {first:.2f} s, then {plain:.3f} s a frame; "
          f"render_policy: {info['frames']} frames in {whole:.1f} s ({whole / info['frames']:.3f} s a frame, "
          f"MP4 + GIF included); {load_note()}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
