"""The ``video`` extra: Gymnasium's ``RecordVideo`` writes an episode of a shielded id with
MoviePy (skipped without the extra, a failure under ``FMPC_EXAMPLES_REQUIRED=1``)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
from example_runner import need
from gymnasium.wrappers import RecordVideo


def test_record_video_writes_an_episode_of_a_shielded_id(tmp_path: Path) -> None:
    need("video", ("moviepy",))
    env = gym.make(
        "fmpc_shield:fmpc_shield/AckermannBarriersShielded-v0",
        render_mode="rgb_array",
        max_episode_steps=8,
    )
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda episode: True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000, videos
