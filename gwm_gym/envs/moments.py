"""Real moments a dream starts from: what the dream needs of the real task at the frame it branches from.

Dimensions: k moments, T context frames, A action history, D action dims, M tokens, C latent channels, H x W the
policy camera.

A dream starts from a moment of a live real twin (:meth:`Moments.of_twins`), of the checkpoint's bank
(:meth:`Moments.of_bank`), or from moments recorded earlier, e.g. the states of an agent's replay buffer
(the constructor). Dreams that draw frames need the frame fields; a state dream that draws none (see
:func:`~gwm_gym.envs.dream_batch.frames_optional`) needs only the observation, the past actions and the reward.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gwm_gym.models.carry import CARRIED
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import PACKED_DIM

FRAME_FIELDS = ("context", "anchors", "rgb")
"""what only dreams that draw frames read"""


@dataclass
class Moments:
    """k real moments (tensors, or arrays turned into tensors).

    Attributes:
        past_actions: ``[k, A - 1, D]`` the actions before the moment's frame, oldest first (zeros before an
            episode's start).
        previous_reward: ``[k]`` the real reward of the step into the moment (0 at an episode's start).
        obs: ``[k, S]`` the task's flat state at the moment, goal included (needed by a model with a state head).
        context: ``[k, T, M, C]`` normalised latents of the context frames (start padded, as
            :meth:`~gwm_gym.envs.real.RealEnv.context_latents` gives them).
        anchors: ``[k, M, 3]`` the episode's token anchors.
        rgb: ``[k, H, W, 3]`` uint8 real policy-camera frame (the appearance memory's start frame).
        carried: ``[k, K, 14]`` the moment's Gaussians a dream carries with its hand (needed by dreams that draw
            frames of a model with ``config.carry_hand``; :meth:`GaussianWorldModel.carried_splats`).
        target: ``[k, 3]`` the point the hand is driven to at the moment (needed by a model whose transition tracks
            it, :attr:`GaussianWorldModel.hand_target`; e.g. :meth:`~gwm_gym.envs.real.RealEnv.hand_target`).
    """

    past_actions: Tensor
    previous_reward: Tensor
    obs: Tensor | None = None
    context: Tensor | None = None
    anchors: Tensor | None = None
    rgb: Tensor | None = None
    carried: Tensor | None = None
    target: Tensor | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None and not isinstance(value, Tensor):
                setattr(self, f.name, torch.as_tensor(np.asarray(value)))

    def __len__(self) -> int:
        return int(self.past_actions.shape[0])

    @classmethod
    def of_twins(cls, twins: Sequence[Any], frames: bool = True, carry: float | None = None) -> Moments:
        """The current moment of each real twin (a reset ``RealEnv``), its frames encoded once per twin where
        ``frames``, with the Gaussians within ``carry`` metres of its hand (default the model's ``carry_hand``; 0:
        none)."""
        encoded: dict[int, tuple[Tensor | None, ...]] = {}
        if frames:
            for twin in twins:
                if id(twin) not in encoded:
                    carried = twin.carried_splats(carry)
                    encoded[id(twin)] = (twin.context_latents()[0], twin.anchors[0],
                                         torch.from_numpy(twin.last_frame.rgb[0]),
                                         None if carried is None else carried[0])
        columns = [torch.stack([encoded[id(t)][j] for t in twins])
                   if frames and encoded[id(twins[0])][j] is not None else None for j in range(4)]
        targets = [t.hand_target() for t in twins]
        return cls(past_actions=torch.cat([t.past_actions() for t in twins]),
                   previous_reward=torch.tensor([t.last_reward for t in twins], dtype=torch.float32),
                   obs=torch.from_numpy(np.stack([t.last_state for t in twins])), context=columns[0],
                   anchors=columns[1], rgb=columns[2], carried=columns[3],
                   target=None if targets[0] is None else torch.from_numpy(np.stack(targets)))

    @classmethod
    def of_bank(cls, model: GaussianWorldModel, index: Sequence[int], carry: float | None = None) -> Moments:
        """The checkpoint's stored starts ``index`` (with their carried Gaussians where ``carry``, default the
        model's ``carry_hand``, is not 0).

        Raises:
            ValueError: ``carry`` is not the radius the bank's carried Gaussians were kept with.
        """
        carry = model.config.carry_hand if carry is None else carry
        if carry and carry != model.config.carry_hand:
            kept = f"of radius {model.config.carry_hand} m" if model.config.carry_hand else "no carried Gaussians"
            raise ValueError(f"this checkpoint's bank keeps {kept}, not of {carry} m: start these dreams from real "
                             "twins (start='real', or reset options from_real), whose frames give them, or train the "
                             f"model with --carry-hand {carry}")
        index = torch.as_tensor(list(index), dtype=torch.long)
        return cls(past_actions=model.bank_actions[index], previous_reward=model.bank_rewards[index],
                   obs=model.bank_obs[index].double() if model.state_head is not None else None,
                   context=model.bank_latents[index], anchors=model.bank_anchors[index], rgb=model.bank_rgb[index],
                   carried=model.bank_carried[index] if carry else None,
                   target=model.bank_targets[index].double() if model.hand_target else None)

    def check(self, model: GaussianWorldModel, frames: bool, count: int, carry: float | None = None) -> None:
        """Raise a ValueError naming the field where these are not ``count`` moments that dreams of ``model``
        (drawing ``frames`` or not, carrying the hand's Gaussians where ``carry``, default the model's
        ``carry_hand``, is not 0) can start from: a missing field they read, a shape that does not fit the model,
        or a value that is not finite."""
        carry = model.config.carry_hand if carry is None else carry
        cfg = model.config.dit
        T, A, D, M, C = cfg.context_frames, cfg.action_history, cfg.action_dim, cfg.num_tokens, cfg.token_dim
        width, height = model.image_size
        shapes = {"past_actions": (count, A - 1, D), "previous_reward": (count,), "obs": (count, model.layout.dim),
                  "context": (count, T, M, C), "anchors": (count, M, 3), "rgb": (count, height, width, 3),
                  "carried": (count, CARRIED, PACKED_DIM), "target": (count, 3)}
        needed = ["past_actions", "previous_reward"] + (["obs"] if model.state_head is not None else [])
        needed += ["target"] if model.hand_target else []
        needed += list(FRAME_FIELDS) + (["carried"] if carry else []) if frames else []
        for name in needed:
            value = getattr(self, name)
            if value is None:
                why = ("these dreams carry the hand's Gaussians (carry_hand)" if name == "carried" else
                       "the model's state transition tracks the hand's target" if name == "target" else
                       "these dreams draw frames" if name in FRAME_FIELDS else "the model has a state head")
                raise ValueError(f"moments need {name} {list(shapes[name])}: {why}")
            if tuple(value.shape) != shapes[name]:
                raise ValueError(f"moments' {name} has shape {list(value.shape)}; need {list(shapes[name])} "
                                 f"({count} moments for this model)")
            if name == "rgb" and value.dtype != torch.uint8:
                raise ValueError(f"moments' rgb must be uint8, got {value.dtype}")
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError(f"moments' {name} holds NaN or inf")
