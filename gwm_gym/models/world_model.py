"""The composed Gaussian World Model: its networks, and how it encodes, dreams, scores and renders.

Dimensions: B batch, N Gaussians, M tokens, C latent channels, T context frames, A action history,
D action dimension, K start contexts in the bank, V cameras, H x W pixels.

Latents outside this module's :meth:`GaussianWorldModel.encode` / :meth:`decode` pair are always the
normalised ones the dynamics works in. Checkpoints are :mod:`gwm_gym.models.checkpoint`'s, the config
:mod:`gwm_gym.models.world_model_config`'s.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from gwm_gym.camera import Camera
from gwm_gym.models.carry import CARRIED, hand_splats, place
from gwm_gym.models.checkpoint import CONFIG_FILE as CONFIG_FILE  # re-exported: imported from here before the move
from gwm_gym.models.checkpoint import WEIGHTS_FILE as WEIGHTS_FILE
from gwm_gym.models.checkpoint import HashCache, load_checkpoint, save_checkpoint
from gwm_gym.models.checkpoint import state_dict_sha256 as state_dict_sha256
from gwm_gym.models.dit import DiT
from gwm_gym.models.edm import Denoiser, EDMConfig, LatentNormalizer, sample
from gwm_gym.models.guidance import GuidanceConfig, guide
from gwm_gym.models.noise import Generators
from gwm_gym.models.reward import RewardHead, RewardOutput
from gwm_gym.models.rollout import autoregressive_rollout
from gwm_gym.models.state import StateHead
from gwm_gym.models.transition import StateTransition
from gwm_gym.models.vae import GaussianVAE
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.render import RenderOutput, rasterize
from gwm_gym.splats import PACKED_DIM, Gaussians


class GaussianWorldModel(nn.Module):
    """Encoder, dynamics, reward head, state head (optional) and renderer of one task or several of one family,
    with each task's static background.

    The methods that depend on the task take ``task [B]``, indices into ``config.tasks`` (:meth:`task_index`);
    None means the only task of a single-task model.

    Args:
        config: the model's configuration.
        camera: the V capture cameras of its tasks (the same for all).
        background: ``[V, H, W, 3]`` render of the static backdrop, composited behind every prediction, or
            ``[K, V, H, W, 3]`` one per task of a K-task model (in ``config.tasks`` order; held as ``[K V, H, W,
            3]``, so a single-task model's buffer keeps its shape).
        bank_size: K, start contexts held (filled by training, stored in the checkpoint): latents, anchors,
            past actions, previous reward, and the real policy-camera frame (the dream's appearance memory);
            with a state head also ``bank_obs [K, S]``, the real flat state of the start frame (goal included);
            with several tasks also ``bank_tasks [K]``, the task of each start; with ``config.carry_hand`` also
            ``bank_carried [K, 256, 14]``, the Gaussians each start carries with the hand; with a transition that
            tracks the hand's target (:attr:`hand_target`) also ``bank_targets [K, 3]``, that target at each start.
    """

    config_class: ClassVar[type[WorldModelConfig]] = WorldModelConfig  # what load rebuilds the config as

    def __init__(self, config: WorldModelConfig, camera: Camera, background: Tensor, bank_size: int = 0) -> None:
        super().__init__()
        self.config = config
        self.layout = config.layout
        # One initialisation seed per network, one draw of the caller's generator each: changing one network's size
        # (e.g. the DiT's inputs) leaves every other network's initial weights, and so a seeded run's other stages,
        # as they were.
        def seeded(build: Callable[[], Any]) -> Any:
            seed = int(torch.randint(2**62, ()))
            with torch.random.fork_rng(devices=[]):
                torch.default_generator.manual_seed(seed)  # the CPU generator alone, as forked
                return build()

        self.vae = seeded(lambda: GaussianVAE(config.vae))
        self.normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.delta_normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.denoiser = seeded(lambda: Denoiser(DiT(config.dit), config.edm.sigma_data))
        self._condition = list(self.layout.condition)  # the state dims the DiT reads
        self._condition_at = [i - self.layout.current.start for i in self._condition]  # in the transition's stats
        self.reward_head = seeded(lambda: RewardHead(config.reward, self.layout))
        self.state_head = seeded(lambda: StateHead(config.state) if config.state is not None else None)
        self.transition = seeded(lambda: StateTransition(config.transition, self.layout)
                                 if config.transition is not None else None)
        T, A, D = config.dit.context_frames, config.dit.action_history, config.dit.action_dim
        M, C = config.vae.num_tokens, config.vae.latent_dim
        self.register_buffer("camera_K", camera.K.float().clone())
        self.register_buffer("camera_world_to_cam", camera.world_to_cam.float().clone())
        self.image_size = (camera.width, camera.height)
        tasks, views = len(config.tasks), camera.K.shape[0]
        if tuple(background.shape[-3:]) != (camera.height, camera.width, 3) or background.numel() != (
                tasks * views * camera.height * camera.width * 3):
            raise ValueError(f"background must be [{tasks}, {views}, {camera.height}, {camera.width}, 3] (tasks, "
                             f"views, H, W, rgb), got {list(background.shape)}")
        self.register_buffer("background", background.float().reshape(tasks * views, *background.shape[-3:]).clone())
        self.register_buffer("bank_latents", torch.zeros(bank_size, T, M, C))
        self.register_buffer("bank_anchors", torch.zeros(bank_size, M, 3))
        self.register_buffer("bank_actions", torch.zeros(bank_size, A - 1, D))
        self.register_buffer("bank_rewards", torch.zeros(bank_size))
        if self.state_head is not None:  # older checkpoints keep their tensor set
            self.register_buffer("bank_obs", torch.zeros(bank_size, self.layout.dim))
        if tasks > 1:
            self.register_buffer("bank_tasks", torch.zeros(bank_size, dtype=torch.long))
        if config.carry_hand:  # each start's Gaussians around the hand (:meth:`carried_splats`)
            self.register_buffer("bank_carried", torch.zeros(bank_size, CARRIED, PACKED_DIM))
        if self.hand_target:
            self.register_buffer("bank_targets", torch.zeros(bank_size, 3))
        width, height = camera.width, camera.height
        self.register_buffer("bank_rgb", torch.zeros(bank_size, height, width, 3, dtype=torch.uint8))  # policy view
        self.hash_cache = HashCache()  # the weights' hash, known from a save or a load until a tensor changes

    @property
    def hand_target(self) -> bool:
        """Whether the model's state transition tracks the hand's target (``TransitionConfig.hand_target``): its
        dreams then hold that target beside the state, from each real start."""
        return self.config.transition is not None and self.config.transition.hand_target

    @property
    def weights_sha256(self) -> str:
        """SHA-256 of the current weights (:func:`state_dict_sha256`): equal hashes mean the same checkpoint (the
        hash known from :meth:`load` or :meth:`save` is reused while no tensor changes, see :class:`HashCache`)."""
        return self.hash_cache.sha256(self)

    @property
    def device(self) -> torch.device:
        """Where the model's weights and buffers are."""
        return self.camera_K.device

    @property
    def camera(self) -> Camera:
        """The capture cameras (float32, on the model's device)."""
        return Camera(self.camera_K, self.camera_world_to_cam, *self.image_size)

    def task_index(self, task: str) -> int:
        """The index of ``task`` in ``config.tasks``.

        Raises:
            ValueError: the model does not cover ``task`` (the message lists the tasks it covers).
        """
        tasks = self.config.tasks
        if task not in tasks:
            raise ValueError(f"the model was trained on {repr(tasks[0]) if len(tasks) == 1 else list(tasks)}, not on "
                             f"{task!r}")
        return self.config.tasks.index(task)

    def bank_starts(self, task: str) -> Tensor:
        """The indices of the bank's starts of ``task`` (all of them for a single-task model)."""
        index = self.task_index(task)
        if len(self.config.tasks) == 1:
            return torch.arange(self.bank_latents.shape[0])
        return (self.bank_tasks == index).nonzero()[:, 0].cpu()

    def encode(self, foreground: Gaussians, anchors: Tensor | None = None,
               obs: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Foreground Gaussians -> ``(normalised latents [B, M, C], anchors [B, M, 3])`` (posterior means).

        Pass the anchors of an episode's first frame for every later frame of it, so token i stays in place, and
        with hand tokens the frames' states ``obs [B, S]``, which move the hand tokens' anchors to each frame.
        """
        if anchors is not None:
            anchors = self.frame_anchors(anchors, obs)
        encoding = self.vae.encode(foreground, anchors=anchors)
        return self.normalizer.normalize(encoding.mean), encoding.anchors

    def hand(self, obs: Tensor | None) -> Tensor | None:
        """The hand positions ``[..., 3]`` of flat states ``obs [..., S]`` when the VAE has hand tokens, else None
        (what :meth:`encode_frames`, :meth:`frame_anchors` and :meth:`decode` take as ``hand``)."""
        if not self.vae.config.hand_tokens or obs is None:
            return None
        return obs[..., self.layout.hand].to(self.device, torch.float32)

    def episode_anchors(self, foreground: Tensor, obs: Tensor | None = None) -> Tensor:
        """``[M, 3]`` anchors of the first of an episode's packed foregrounds ``[F, N, 14]``, used for every
        frame of the episode (see :meth:`encode_frames`): its FPS anchors, then with hand tokens those around the
        hand of its first state ``obs[0]`` (``obs [F, S]`` or ``[S]``; needed then)."""
        hand = self.hand(None if obs is None else obs.reshape(-1, obs.shape[-1])[:1])
        return self.vae.anchors(Gaussians.unpack(foreground[:1]), hand=hand)[0]

    def frame_anchors(self, anchors: Tensor, obs: Tensor | None) -> Tensor:
        """Episode ``anchors [..., M, 3]`` moved to the frames of states ``obs [..., S]``: the hand tokens' anchors
        follow the hand (the anchors unchanged without hand tokens).

        Raises:
            ValueError: hand tokens and no ``obs``.
        """
        return self.vae.follow_hand(anchors, self.hand(obs))

    @torch.no_grad()
    def encode_frames(self, foreground: Tensor, anchors: Tensor, chunk: int = 64, obs: Tensor | None = None) -> Tensor:
        """Raw (unnormalised) posterior means ``[F, M, C]`` of one episode's packed foregrounds ``[F, N, 14]``,
        all encoded with the episode's ``anchors [M, 3]`` (with hand tokens moved to each frame's state of
        ``obs [F, S]``), ``chunk`` frames at a time."""
        frame_anchors = self.frame_anchors(anchors.expand(len(foreground), -1, -1), obs)
        return torch.cat([self.vae.encode(Gaussians.unpack(part), anchors=a).mean
                          for part, a in zip(foreground.split(chunk), frame_anchors.split(chunk))])

    def decode(self, latents: Tensor, anchors: Tensor | None = None, obs: Tensor | None = None,
               carried: Tensor | None = None) -> Gaussians:
        """Normalised latents ``[B, M, C]`` -> foreground Gaussians; with hand tokens around the episode
        ``anchors [B, M, 3]`` moved to the states ``obs [B, S]`` of these frames (both needed then; the VAE
        refuses their absence); with ``carried [B, K, 14]`` (:meth:`carried_splats`) those Gaussians added at the
        hands of ``obs`` (needed then).

        Raises:
            ValueError: ``carried`` without ``obs``.
        """
        if anchors is not None:
            anchors = self.frame_anchors(anchors.expand(len(latents), -1, -1), obs)
        decoded = self.vae.decode(self.normalizer.denormalize(latents), anchors)
        if carried is None:
            return decoded
        if obs is None:
            raise ValueError("carried splats are drawn at the frames' hands: pass the frames' states obs")
        hand = obs[..., self.layout.hand].to(self.device, torch.float32)
        return Gaussians.cat([decoded, place(carried.expand(len(latents), -1, -1), hand)])

    def carried_splats(self, foreground: Tensor, obs: Tensor, radius: float | None = None) -> Tensor | None:
        """``[B, K, 14]`` the Gaussians of the packed start foregrounds ``[B, N, 14]`` within ``radius`` (default
        ``config.carry_hand``) of the hands of their states ``obs [B, S]``, which :meth:`decode` draws at later
        hands (:mod:`gwm_gym.models.carry`); None when the radius is 0."""
        radius = self.config.carry_hand if radius is None else radius
        if not radius:
            return None
        hand = obs[..., self.layout.hand].to(foreground.device, torch.float32)
        return hand_splats(foreground.float(), hand, radius)

    def render(self, foreground: Gaussians, views: list[int] | None = None, task: Tensor | None = None) -> RenderOutput:
        """The full frame of the capture cameras ``views`` (indices; default all, view 0 the policy camera): the
        foreground over the static background of its task (``task [B]``; None for a single-task model).

        Raises:
            ValueError: a model of several tasks is given no ``task``.
        """
        B, tasks, camera = foreground.batch_size, len(self.config.tasks), self.camera
        backgrounds = self.background.reshape(tasks, -1, *self.background.shape[1:])  # [K, V, H, W, 3]
        if views is not None:  # before the per-row pick, which copies
            backgrounds, camera = backgrounds[:, views], camera[views]
        if task is None:
            if tasks > 1:
                raise ValueError(f"this model covers {list(self.config.tasks)}: pass task, [B] indices into them")
            background = backgrounds[0].expand(B, *backgrounds.shape[1:])
        else:
            background = backgrounds[task.to(self.device)]
        background = background.to(foreground.dtype)
        return rasterize(foreground, camera.to(foreground.device), background, self.config.scenes.render)

    def diffusion_target(self, next_latents: Tensor, last_latents: Tensor) -> Tensor:
        """What the diffusion models for a transition: the normalised change (residual) or the next frame."""
        if self.config.residual:
            return self.delta_normalizer.normalize(next_latents - last_latents)
        return next_latents

    def to_frame(self, sampled: Tensor, last_latents: Tensor) -> Tensor:
        """Inverse of :meth:`diffusion_target`: the next frame's latents from a sample."""
        return last_latents + self.delta_normalizer.denormalize(sampled) if self.config.residual else sampled

    def dynamics_context(self, window: Tensor) -> Tensor:
        """What the DiT is conditioned on for a window of frames ``[B, T, M, C]`` (same shape): with
        ``delta_context`` the normalised changes ``x_{i+1} - x_i`` of consecutive frames, then the last frame."""
        if not self.config.delta_context:
            return window
        return torch.cat([self.delta_normalizer.normalize(window[:, 1:] - window[:, :-1]), window[:, -1:]], dim=1)

    def predict(
        self, context: Tensor, history: Tensor, anchors: Tensor, generator: Generators,
        states: Tensor | None = None, edm: EDMConfig | None = None, task: Tensor | None = None,
        points: Tensor | None = None,
    ) -> Tensor:
        """Sample the next frame's latents ``[B, M, C]`` from ``context [B, T, M, C]`` and ``history [B, A, D]``;
        ``generator`` is one, or one per row (see :func:`~gwm_gym.models.edm.sample`);
        a model with a state transition also needs the DiT's ``states`` (:meth:`dynamics_states`), and one whose
        DiT has point inputs its ``points`` (:meth:`dynamics_points`). ``edm`` replaces the model's sampler
        settings (e.g. fewer steps, bfloat16 calls)."""
        edm = edm or self.config.edm
        cond = self.dit_condition(anchors, task, states, points)
        frames = self.dynamics_context(context)
        with torch.autocast(context.device.type, torch.bfloat16, enabled=edm.precision == "bfloat16"), \
                warnings.catch_warnings():  # RMSNorm of bfloat16 inputs runs unfused, as it should here
            warnings.filterwarnings("ignore", "Mismatch dtype between input and weight", UserWarning)
            memory = self.denoiser.network.context_memory(frames, cond.get("positions"))  # once for every call
            sampled = sample(self.denoiser, tuple(context[:, 0].shape), edm, generator, device=context.device,
                             dtype=context.dtype, context=frames, actions=history, context_memory=memory, **cond)
        return self.to_frame(sampled.to(context.dtype), context[:, -1])

    def dit_condition(self, anchors: Tensor, task: Tensor | None = None, states: Tensor | None = None,
                      points: Tensor | None = None) -> dict[str, Tensor]:
        """The DiT's keyword conditioning besides context and actions: the token ``anchors [B, M, 3]`` where its
        positions are xyz, the ``task [B]`` of a model of several, and ``states`` (:meth:`dynamics_states`) and
        ``points`` (:meth:`dynamics_points`) where given, on the anchors' device and dtype."""
        cond = {"positions": anchors} if self.config.dit.positions == "xyz" else {}
        if self.config.dit.num_tasks:
            cond["task"] = task
        if states is not None:
            cond["states"] = states.to(anchors)
        if points is not None:
            cond["points"] = points.to(anchors)
        return cond

    def dynamics_states(self, obs: Tensor, next_obs: Tensor) -> Tensor:
        """The DiT's state input ``[B, 2 c]``: the layout's ``condition`` dims (c of them) of the states
        ``[B, S]`` of the last context frame and of the target frame, normalised by the transition's statistics
        (float32)."""
        if self.transition is None:
            raise ValueError("this model has no state transition; its dynamics take no states")
        mean, std = self.transition.mean[self._condition_at], self.transition.std[self._condition_at]
        parts = [(o[:, self._condition].to(mean) - mean) / std for o in (obs, next_obs)]
        return torch.cat(parts, dim=1)

    def dynamics_points(self, obs: Tensor, next_obs: Tensor) -> Tensor | None:
        """The DiT's point input ``[B, P, 3]`` (metres): the hand, then the object, of the states ``[B, S]`` of the
        last context frame and of the target frame; None for a DiT without point inputs."""
        if not self.config.dit.point_inputs:
            return None
        layout = self.layout
        parts = [layout.hand] + ([layout.object] if layout.object is not None else [])
        return torch.stack([o[:, part].float() for o in (obs, next_obs) for part in parts], dim=1)

    def guided(self, latents: Tensor, anchors: Tensor, obs: Tensor, guidance: GuidanceConfig) -> Tensor:
        """Frames ``latents [B, M, C]`` guided (:func:`~gwm_gym.models.guidance.guide`) to show the hand of the
        states ``obs [B, S]`` as the state head reads it."""
        if not guidance.steps:
            return latents
        layout = self.layout
        hand = slice(layout.hand.start - layout.current.start, layout.hand.stop - layout.current.start)
        with torch.inference_mode(False):
            anchors = anchors.clone()  # a normal tensor, which autograd can save, whatever mode the caller is in
        return guide(latents, lambda x: self.predict_state(x, anchors)[:, hand], obs[:, layout.hand], guidance)

    def dream_step(
        self, context: Tensor, history: Tensor, anchors: Tensor, generator: torch.Generator, obs: Tensor | None,
        edm: EDMConfig | None = None, task: Tensor | None = None, guidance: GuidanceConfig | None = None,
        target: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """One dream transition: ``(next latents [B, M, C], next state [B, S] or None)``; ``edm`` as
        :meth:`predict`'s, ``guidance`` replaces the model's (``config.guidance``), ``target [B, 3]`` the hand's
        target at ``obs`` for a model that tracks it (:attr:`hand_target`; the caller advances its own copy with
        ``transition.next_target``).

        With a state transition the state ``obs [B, S]`` is advanced first and the next frame is drawn
        conditioned on both states, then guided to the new state's hand (:mod:`gwm_gym.models.guidance`); without
        one (older checkpoints) the next frame is drawn first and its current state read off it by the state head,
        the previous half being the last frame's; without a state head either (or with ``obs`` None) no state is
        tracked. The goal is carried unchanged.

        Raises:
            ValueError: a model with a state transition is given no ``obs`` (its DiT needs the states).
        """
        if self.transition is not None:
            if obs is None:
                raise ValueError("this model's dynamics are conditioned on the robot state: pass obs, the "
                                 "observation of the last context frame")
            next_obs = self.transition(obs, history, task, target)
            states, points = self.dynamics_states(obs, next_obs), self.dynamics_points(obs, next_obs)
            frame = self.predict(context, history, anchors, generator, states, edm, task, points)
            return self.guided(frame, anchors, next_obs, guidance or self.config.guidance), next_obs
        frame = self.predict(context, history, anchors, generator, edm=edm, task=task)
        if obs is None or self.state_head is None:
            return frame, None
        current = self.predict_state(frame, anchors).to(obs)
        layout = self.layout
        return frame, layout.assemble(current, obs[:, layout.current], obs[:, layout.goal])

    def sample_spread(
        self, frame: Tensor, context: Tensor, history: Tensor, anchors: Tensor, generator: Generators, draws: int,
        obs: Tensor | None = None, next_obs: Tensor | None = None, edm: EDMConfig | None = None,
        task: Tensor | None = None, guidance: GuidanceConfig | None = None,
    ) -> Tensor:
        """How much the DiT's next frame depends on its sampling noise: ``[B]``, the mean over tokens and channels
        of the standard deviation of ``frame [B, M, C]`` (one draw of :meth:`predict`) and ``draws`` more drawn
        from ``generator`` (one, or one per row: row b's ``draws`` rows then all come from its generator), in
        normalised latent units. A model with a state transition is given the states of the last context frame
        and of the target frame (``obs``, ``next_obs`` [B, S]), as :meth:`dream_step` conditions on them, and
        each extra draw is guided to ``next_obs`` as :meth:`dream_step` guides its frame (``guidance`` as there),
        so that a guided ``frame`` is compared with guided draws."""
        states = points = None
        if self.transition is not None:
            states, points = self.dynamics_states(obs, next_obs), self.dynamics_points(obs, next_obs)

        def repeat(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.repeat_interleave(draws, dim=0)

        rows = generator if isinstance(generator, torch.Generator) else [g for g in generator for _ in range(draws)]
        more = self.predict(repeat(context), repeat(history), repeat(anchors), rows, repeat(states), edm,
                            repeat(task), repeat(points))
        if self.transition is not None:
            more = self.guided(more, repeat(anchors), repeat(next_obs), guidance or self.config.guidance)
        drawn = torch.cat([frame[:, None], more.unflatten(0, (len(frame), draws))], dim=1)
        return drawn.std(dim=1).mean(dim=(-2, -1))

    def rollout(
        self, context: Tensor, actions: Tensor, past_actions: Tensor, anchors: Tensor, generator: torch.Generator,
        obs: Tensor | None = None, task: Tensor | None = None, target: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """Open loop from ``context [B, T, M, C]``, future ``actions [B, H, D]``, ``past_actions [B, A - 1, D]``
        and the state ``obs [B, S]`` of the last context frame (needed by a model with a state transition), with the
        hand's ``target [B, 3]`` there for a model that tracks it (:attr:`hand_target`): :meth:`dream_step` stepped
        by :func:`~gwm_gym.models.rollout.autoregressive_rollout`.

        Returns:
            ``(latents [B, H, M, C], states [B, H, S] or None)`` of the H predicted frames.

        Raises:
            ValueError: a model with a state transition is given no ``obs``.
        """
        observed: list[Tensor] = []
        targets = [target]

        def step(window: Tensor, history: Tensor) -> Tensor:
            frame, next_obs = self.dream_step(window, history, anchors, generator, observed[-1] if observed else obs,
                                              task=task, target=targets[-1])
            if next_obs is not None:
                observed.append(next_obs)
            if targets[-1] is not None:
                targets.append(self.transition.next_target(targets[-1], history[:, -1], task))
            return frame

        frames = autoregressive_rollout(step, context, actions, past_actions)
        return frames, torch.stack(observed, dim=1) if observed else None

    def reward(
        self, latents: Tensor, actions: Tensor, previous_reward: Tensor, anchors: Tensor,
        state: tuple[Tensor, Tensor] | None = None, *, observation: Tensor | None = None, task: Tensor | None = None,
    ) -> RewardOutput:
        """Reward and success of transitions; see :meth:`gwm_gym.models.reward.RewardHead.forward` (a head with
        ``state_dim > 0`` needs ``observation``, e.g. from :meth:`observations`)."""
        return self.reward_head(latents, actions, previous_reward, anchors, state, observation=observation, task=task)

    def predict_state(self, latents: Tensor, anchors: Tensor) -> Tensor:
        """The current state ``[B, s]`` (the layout's current part, in the task's units) of frames given by
        their normalised latents ``[B, M, C]`` and anchors ``[B, M, 3]``.

        Raises:
            ValueError: the model has no state head, or the shapes do not fit it.
        """
        if self.state_head is None:
            raise ValueError("this model has no state head (checkpoint trained before state heads existed); "
                             "retrain it with `gwm-gym train`")
        return self.state_head(latents, anchors)

    def observations(self, latents: Tensor, anchors: Tensor, goal: Tensor, previous: Tensor | None = None) -> Tensor:
        """The flat states ``[B, L, S]`` of a sequence of frames as the dream knows them: each frame's predicted
        current state, the previous frame's prediction as its previous part (where the layout has one), and the
        real goal.

        Args:
            latents: ``[B, L, M, C]`` consecutive frames (normalised latents).
            anchors: ``[B, M, 3]``.
            goal: ``[B, 3]`` the episode's goal, metres.
            previous: ``[B, s]`` the state of the frame before the first, or None for an episode's start (where
                MetaWorld's previous half equals the current one).

        Raises:
            ValueError: the model has no state head, or the shapes do not fit.
        """
        B, L, M, C = latents.shape
        current = self.predict_state(latents.reshape(B * L, M, C), anchors.repeat_interleave(L, dim=0))
        current = current.reshape(B, L, -1)
        first = current[:, :1] if previous is None else previous[:, None]
        previous = torch.cat([first, current[:, :-1]], dim=1)
        return self.layout.assemble(current, previous, goal[:, None].expand(B, L, -1))

    @property
    def heads(self) -> list[str]:
        """The model's heads besides the VAE (:attr:`WorldModelConfig.heads`), recorded by :meth:`save`."""
        return self.config.heads

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write the checkpoint ``path`` (:func:`~gwm_gym.models.checkpoint.save_checkpoint`); returns ``path``."""
        return save_checkpoint(self, path, extra)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> GaussianWorldModel:
        """The model of the checkpoint ``path`` (:func:`~gwm_gym.models.checkpoint.load_checkpoint`)."""
        return load_checkpoint(cls, path, device)
