"""Expert demonstrations in an off-policy agent's replay buffer: the task's scripted expert, with Gaussian noise,
plays whole episodes in the agent's own training world (the dream, or the real twin) before learning starts.
Where the observation holds no state (latent, splat or rgb observations), the expert acts on the env's
``info["state"]``: in a dream its own predicted state, so the demonstration is dreamed end to end.

Dimensions: B envs, S flat state dims.

Seeding the buffer with successful episodes is the usual cure for a sparse-reward task that random exploration
rarely solves (FetchPush: a random arm almost never moves the block to the goal): with hindsight relabelling
every demonstrated push teaches the critic what pushing does. The transitions go in through SB3's own
``_store_transition``, as the agent's would, so terminal observations, timeouts and HER's episode bookkeeping are
those of ordinary collection.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from tqdm import tqdm

from gwm_gym.capture import family_of, goal_conditioned
from gwm_gym.envs.observations import ObsMode, obs_modes


def expert_input(obs: Any, task: str, obs_mode: ObsMode) -> np.ndarray:
    """The flat states ``[B, S]`` the task's expert reads, from a batch of observations of a mode with ``state``.

    A goal-conditioned observation holds the state without its goal, which ``desired_goal`` completes.

    Raises:
        ValueError: ``obs_mode`` has no ``state`` (the expert acts on the task's state).
    """
    if "state" not in obs_modes(obs_mode):
        raise ValueError(f"expert demonstrations read the task's state, and obs_mode {obs_mode!r} has no 'state'")
    if not goal_conditioned(task):
        return np.asarray(obs["state"] if isinstance(obs, dict) else obs)
    state = obs["observation"]
    state = state["state"] if isinstance(state, dict) else state
    return np.concatenate([state, obs["desired_goal"]], axis=-1)


def add_demonstrations(agent: OffPolicyAlgorithm, task: str, obs_mode: ObsMode, episodes: int, noise_std: float,
                       seed: int, progress: bool = False) -> int:
    """Play ``episodes`` expert episodes (rounded up to a multiple of B) in ``agent.env`` into its replay buffer.

    Args:
        agent: an SB3 off-policy agent whose env is a B-env ``VecEnv`` of ``task``.
        task: the task, whose family's scripted expert acts.
        obs_mode: the env's observation mode (it must hold ``state``).
        episodes: how many episodes, >= 1.
        noise_std: std of the N(0, noise_std^2) noise added to every expert action before clipping to [-1, 1].
        seed: seed of the noise.
        progress: show a progress bar.

    Returns:
        The transitions added. The agent's ``_last_obs`` is left at the env's current observation, so
        ``learn(..., reset_num_timesteps=False)`` goes on from there; ``num_timesteps`` is unchanged.
    """
    if episodes < 1 or noise_std < 0:
        raise ValueError(f"need episodes >= 1 and noise_std >= 0, got {episodes} and {noise_std}")
    from_info = "state" not in obs_modes(obs_mode)
    if from_info and goal_conditioned(task):
        raise ValueError(f"expert demonstrations of the goal task {task!r} read the state from the observation, "
                         f"and obs_mode {obs_mode!r} has no 'state'")
    env, expert, rng = agent.env, family_of(task).expert(task), np.random.default_rng(seed)
    obs, finished, added = env.reset(), 0, 0
    # reset infos from the base env: wrappers such as VecMonitor keep an empty list of their own
    states = _info_states(env.unwrapped.reset_infos, obs_mode) if from_info else expert_input(obs, task, obs_mode)
    with tqdm(total=episodes, desc=f"expert demonstrations {task}", disable=not progress) as bar:
        while finished < episodes:
            actions = np.stack([expert(state) for state in states])
            actions = np.clip(actions + rng.normal(0.0, noise_std, actions.shape), -1, 1).astype(np.float32)
            new_obs, rewards, dones, infos = env.step(actions)
            agent._last_obs = obs
            agent._store_transition(agent.replay_buffer, agent.policy.scale_action(actions), new_obs, rewards, dones,
                                    infos)
            obs, added = new_obs, added + env.num_envs
            finished += int(dones.sum())
            bar.update(min(int(dones.sum()), episodes - bar.n))
            if not from_info:
                states = expert_input(obs, task, obs_mode)
            else:  # a finished env's info is its last step's; the restart's is in reset_infos
                reset_infos = env.unwrapped.reset_infos
                states = _info_states([reset_infos[i] if done else info for i, (done, info) in
                                       enumerate(zip(dones, infos))], obs_mode)
    agent._last_obs = obs
    return added


def _info_states(infos: list[dict[str, Any]], obs_mode: ObsMode) -> np.ndarray:
    """``[B, S]``: the envs' states from their infos' ``"state"``."""
    if any("state" not in info for info in infos):
        raise ValueError(f"expert demonstrations with obs_mode {obs_mode!r} act on the env's info['state'], which this "
                         "env does not give (the real twin and dreams of a model with a state head give it)")
    return np.stack([np.asarray(info["state"]) for info in infos])
