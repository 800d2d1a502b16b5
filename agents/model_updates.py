"""The world model's updates in an MBPO run: its start from the seed episodes, then a gradient step every few steps.

Every ``model_update_every`` real steps the world model's state transition and reward head (and, in a frame mode,
the DiT) take one gradient step on windows of the real episodes kept (:class:`~gwm_gym.finetune.ModelUpdater`); the
VAE and the state head stay as they are. With ``init="seed-data"`` the transition and reward head first start
afresh and train on the run's seed episodes alone (``seed_model_steps`` updates at ``seed_model_lr``), as the paper
does not pretrain.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import TYPE_CHECKING, Any

import torch

from gwm_gym.data.runs import BehaviourRun
from gwm_gym.finetune import ModelUpdater, UpdateConfig
from gwm_gym.models.reward import RewardHead
from gwm_gym.models.transition import StateTransition
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.batches import StateRun

if TYPE_CHECKING:
    from gwm_gym.agents.mbpo import MBPOConfig


class ModelUpdates:
    """The run's updates of ``model`` (in place) on the real episodes it is given; none without ``imagination`` (the
    model-free baseline).

    Args:
        config: the run (its ``imagination``, ``init``, ``model_update`` and seeding settings).
        model: the world model.

    Attributes:
        updater: the model's updater (None without imagination).
        seeded: whether the model is ready to dream (always with ``init="pretrained"``).
        losses: the losses of every update since the last progress row.
    """

    def __init__(self, config: MBPOConfig, model: GaussianWorldModel) -> None:
        self.config, self.model = config, model
        self.updater = ModelUpdater(model, config.model_update, config.seed) if config.imagination else None
        self.seeded = config.init == "pretrained"
        self.losses: list[dict[str, float]] = []

    def add(self, run: BehaviourRun) -> None:
        """Train on a new real episode too (on its frames too where it was captured)."""
        if self.updater is None:
            return
        self.updater.add([StateRun.of(run)])
        if run.captured:
            self.updater.add_frames([run])

    def forget(self, count: int) -> None:
        """Train no more on the ``count`` oldest episodes given."""
        if self.updater is not None and count:
            self.updater.forget(count)

    def step(self) -> None:
        """One update, its losses kept for the next progress row."""
        self.losses.append(self.updater.step())

    def seed(self, runs: list[BehaviourRun]) -> None:
        """init "seed-data": the transition (its statistics fitted to the seed episodes ``runs``) and reward head
        trained afresh on them alone; the updates then go on from there (with a seed of their own)."""
        model, config = self.model, self.config
        transition = replace(model.transition.config, ensemble=config.ensemble or model.transition.config.ensemble)
        model.config = replace(model.config, transition=transition)
        model.transition = StateTransition(transition, model.layout).to(model.device)
        model.reward_head = RewardHead(model.reward_head.config, model.layout).to(model.device)
        states = [StateRun.of(r).to(model.device) for r in runs]
        model.transition.fit(torch.cat([r.obs[:-1] for r in states]), torch.cat([r.obs[1:] for r in states]))
        seeding = ModelUpdater(model, UpdateConfig(**{**asdict(config.model_update), "lr": config.seed_model_lr,
                                                      "dynamics_batch": 0}), config.seed)
        seeding.add(states)
        for _ in range(config.seed_model_steps):
            seeding.step()
        self.updater = ModelUpdater(model, config.model_update, config.seed + 1)
        self.updater.add(states)
        self.updater.add_frames([r for r in runs if r.captured])
        self.seeded = True

    def state_dict(self) -> dict[str, Any] | None:
        """The updater's state (optimiser, generator, ...; None without an updater)."""
        return None if self.updater is None else self.updater.state_dict()

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        if self.updater is not None:
            self.updater.load_state_dict(state)
