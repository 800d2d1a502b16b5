"""A dream rollout beside the real one: the real twin driven by a policy, the dream fed the same actions."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from gwm_gym.capture import family_of
from gwm_gym.envs.dream import side_by_side
from gwm_gym.metrics import psnr


@dataclass
class Comparison:
    """Per-step results of one side-by-side rollout.

    Attributes:
        frames: ``[T, H, 3 W, 3]`` uint8 real | dream | error frames.
        psnr: ``[T]`` dB of the dream frame against the real one.
        real_reward, dream_reward: ``[T]`` rewards. real_success, dream_success: ``[T]`` bool.
    """

    frames: np.ndarray
    psnr: np.ndarray
    real_reward: np.ndarray
    dream_reward: np.ndarray
    real_success: np.ndarray
    dream_success: np.ndarray


def expert_policy(task: str) -> Callable[[dict], np.ndarray]:
    """The scripted expert of ``task``'s family, reading the real twin's ``info["state"]``."""
    expert = family_of(task).expert(task)
    return lambda info: np.clip(expert(info["state"]), -1, 1).astype(np.float32)


def compare_rollout(real: gym.Env, dream: gym.Env, policy: Callable[[dict], np.ndarray], steps: int,
                    seed: int = 0) -> Comparison:
    """Reset ``real`` with ``seed``, branch ``dream`` from it, then step both with ``policy(real info)``.

    Both envs must have ``render_mode="rgb_array"``; the dream runs open loop (it never sees real frames again).
    """
    _, info = real.reset(seed=seed)
    dream.reset(seed=seed, options={"from_real": real})
    frames, values, rewards, successes = [], [], [], []
    for _ in range(steps):
        action = policy(info)
        _, real_reward, _, real_done, info = real.step(action)
        _, dream_reward, _, dream_done, dream_info = dream.step(action)
        a, b = real.render(), dream.render()
        frames.append(side_by_side(a, b))
        values.append(float(psnr(torch.from_numpy(b).float() / 255, torch.from_numpy(a).float() / 255)))
        rewards.append((real_reward, dream_reward))
        successes.append((info["success"], dream_info["success"]))
        if real_done or dream_done:
            break
    r, s = np.array(rewards, dtype=np.float64), np.array(successes, dtype=bool)
    return Comparison(np.stack(frames), np.array(values), r[:, 0], r[:, 1], s[:, 0], s[:, 1])


def write_video(frames: np.ndarray, path: Path, fps: int = 10, scale: int = 3) -> None:
    """Frames ``[T, H, W, 3]`` uint8 as a looping GIF (or MP4 when ``path`` ends in .mp4), upscaled."""
    import imageio.v3 as imageio

    from gwm_gym.atomic import write_atomic

    big = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    write_atomic(path, lambda f: imageio.imwrite(f, list(big), extension=Path(path).suffix,
                                                 duration=round(1000 / fps, -1), loop=0))  # ms, in 10 ms steps
