"""The behaviour-cloning policy: its per-step inputs and its network.

Dimensions: B batch, F frames of an episode, T = F - 1 steps, H history steps (oldest first, the last one now),
L context frames, A action history, M tokens, C latent channels, W the DiT's width, S the flat state, E frame
features, P state inputs, D action dims, K action outputs (H for the transformer, 1 for the MLP), h x w an image.

Inputs: an :class:`Encoder` gives one step's frame input, alike from a demonstration (all its steps at once) and from
the real twin (:class:`PolicyObservation`, one step at a time), beside the state vector every head gets
(:func:`state_dims`). The network (:class:`BCPolicy`): frozen features standardised, or an image through a CNN
trained with the head, then an MLP over the last H steps or a causal transformer over them; it is saved as one
safetensors file with its config.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_bytes
from stable_baselines3.common.torch_layers import NatureCNN
from torch import Tensor, nn

from gwm_gym.atomic import write_bytes_atomic
from gwm_gym.capture import Frame, StateLayout
from gwm_gym.config_json import from_json
from gwm_gym.data import Episode
from gwm_gym.envs.observations import FramePipeline
from gwm_gym.models.features import GWMFeatures, pool_tokens
from gwm_gym.models.rollout import context_window
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.wrappers.moment import MomentObservation

HEADS = ("mlp", "transformer")
POLICY_FORMAT = 1


# --- what the heads and the GWM read of the state


def state_dims(layout: StateLayout, state: str, goal: bool) -> list[int]:
    """The dims of the flat state ``[S]`` every head gets, of the frame and of one simulator step before:
    ``state="robot"`` the hand xyz and gripper opening, ``"dit"`` the whole current part (robot and objects: all the
    state transition and the DiT read), ``"none"`` none; ``goal`` adds the goal xyz."""
    robot = [*range(layout.hand.start, layout.hand.stop), *range(layout.gripper.start, layout.gripper.stop)]
    halves = [layout.current] + ([layout.previous] if layout.previous is not None else [])
    offsets = {"robot": [i - layout.current.start for i in robot], "dit": range(layout.current_dim), "none": []}[state]
    dims = [half.start + o for half in halves for o in offsets]
    return dims + (list(range(layout.goal.start, layout.goal.stop)) if goal else [])


def state_parts(layout: StateLayout, dims: list[int]) -> list[str]:
    """The parts of the flat state that ``dims`` cover, in words (``"hand"``, ``"previous objects"``, ``"goal"``)."""
    parts = []
    for d in dims:
        previous = layout.previous is not None and layout.previous.start <= d < layout.previous.stop
        if layout.goal.start <= d < layout.goal.stop:
            name = "goal"
        else:
            o = d - (layout.previous.start if previous else layout.current.start) + layout.current.start
            name = ("hand" if layout.hand.start <= o < layout.hand.stop else
                    "gripper" if layout.gripper.start <= o < layout.gripper.stop else "objects")
            name = f"previous {name}" if previous else name
        parts += [] if name in parts else [name]
    return parts


def with_seen_state(model: GaussianWorldModel, obs: Tensor, latents: Tensor, anchors: Tensor,
                    kept: list[int]) -> Tensor:
    """``obs [B, S]`` with every dim of its current and previous parts outside ``kept`` replaced by the model's state
    head on the current frame (``latents [B, M, C]``, ``anchors [B, M, 3]``): what the GWM may read of a state that
    not every head gets. The previous part takes the same reading (no motion within a simulator step)."""
    layout, kept = model.layout, set(kept)
    halves = [layout.current] + ([layout.previous] if layout.previous is not None else [])
    replaced = [(half.start + o, o) for half in halves for o in range(layout.current_dim) if half.start + o not in kept]
    if not replaced:
        return obs
    seen = model.predict_state(latents, anchors).to(obs)  # [B, current_dim]
    obs = obs.clone()
    obs[:, [d for d, _ in replaced]] = seen[:, [o for _, o in replaced]]
    return obs


# --- encoders: a demonstration's frames all at once, and the twin's one step at a time


class Encoder:
    """One step's frame input of the policy, from a demonstration and from the real twin's observation."""

    obs_mode: str
    """the real twin's observation mode this encoder reads"""
    shape: tuple[int, ...]
    """one step's frame input"""
    dtype: type = np.float32

    def episode(self, episode: Episode) -> Tensor:
        """``[T, *shape]``: the input at each step of ``episode`` (its frames 0 .. T - 1)."""
        raise NotImplementedError

    def wrap(self, env: gym.Env) -> gym.Env:
        """The twin as this encoder reads it."""
        return env

    def observe(self, obs: Any) -> np.ndarray:
        """``[*shape]`` of one observation of :meth:`wrap`'s env."""
        raise NotImplementedError


def episode_latents(pipeline: FramePipeline, episode: Episode) -> tuple[Tensor, Tensor]:
    """``(latents [F, M, C], anchors [1, M, 3])`` of a demonstration's frames, as the real twin encodes its own (with
    each frame's state, which a VAE with hand tokens reads)."""
    foregrounds = [pipeline.foreground(Frame(episode.rgb[i], episode.depth[i], episode.camera))
                   for i in range(episode.num_frames)]
    anchors = pipeline.anchors(foregrounds[0], episode.obs[0])
    return pipeline.latents(foregrounds, anchors, list(episode.obs)), anchors


class GWMEncoder(Encoder):
    """:class:`~gwm_gym.models.features.GWMFeatures` of each moment: ``[E]`` (E = 2 W for ``"max_mean"``, else W),
    read from the twin through :class:`~gwm_gym.wrappers.moment.MomentObservation`.

    Args:
        model: the world model (with a state transition and, where ``kept`` leaves state out, a state head).
        task: the task (the model may cover several).
        pool: over the tokens, one of :data:`~gwm_gym.models.features.POOLS`.
        kept: the state dims every head gets, which the DiT may read from the simulator.
    """

    obs_mode = "state"  # MomentObservation captures and encodes the frames itself

    def __init__(self, model: GaussianWorldModel, task: str, pool: str, kept: list[int]) -> None:
        self.model, self.kept = model, kept
        self.features = GWMFeatures(model, pool=pool, task=task)
        self.pipeline = FramePipeline(model)
        self.shape = (self.features.features_dim,)

    def __call__(self, context: Tensor, anchors: Tensor, past_actions: Tensor, obs: Tensor) -> Tensor:
        """``[B, E]`` of moments: ``context [B, L, M, C]``, ``anchors [B, M, 3]``, ``past_actions [B, A - 1, D]``,
        ``obs [B, S]``."""
        obs = with_seen_state(self.model, obs, context[:, -1], anchors, self.kept)
        return self.features(context, anchors, past_actions, obs)

    @torch.no_grad()
    def episode(self, episode: Episode) -> Tensor:
        latents, anchors = episode_latents(self.pipeline, episode)
        dit, T, device = self.model.config.dit, episode.num_steps, self.model.device
        actions = torch.from_numpy(episode.action).to(device)
        context, past = context_window(latents, actions, torch.arange(T), dit.context_frames, dit.action_history)
        obs = torch.from_numpy(episode.obs[:T]).to(device)
        return self(context, anchors.expand(T, -1, -1), past, obs).cpu()

    def wrap(self, env: gym.Env) -> gym.Env:
        return MomentObservation(env)

    @torch.no_grad()
    def observe(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        moment = {k: torch.from_numpy(v)[None].to(self.model.device) for k, v in obs.items()}
        return self(moment["context"], moment["anchors"], moment["past_actions"], moment["obs"])[0].cpu().numpy()


class VAEEncoder(Encoder):
    """The current frame's normalised latents ``[M, C]``, pooled (:func:`pool_tokens`)."""

    obs_mode = "latent"

    def __init__(self, model: GaussianWorldModel, pool: str) -> None:
        self.pool, self.pipeline = pool, FramePipeline(model)
        M, C = model.config.vae.num_tokens, model.config.vae.latent_dim
        self.shape = (M * C if pool == "flatten" else (2 * C if pool == "max_mean" else C),)

    @torch.no_grad()
    def episode(self, episode: Episode) -> Tensor:
        return pool_tokens(episode_latents(self.pipeline, episode)[0][: episode.num_steps], self.pool).cpu()

    @torch.no_grad()
    def observe(self, obs: np.ndarray) -> np.ndarray:
        return pool_tokens(torch.from_numpy(obs)[None], self.pool)[0].numpy()


class ImageEncoder(Encoder):
    """The policy camera's RGB ``[h, w, 3]`` uint8 as it is (the policy's CNN learns to read it)."""

    obs_mode = "rgb"
    dtype = np.uint8

    def __init__(self, model: GaussianWorldModel) -> None:
        width, height = model.image_size
        self.shape = (height, width, 3)

    def episode(self, episode: Episode) -> Tensor:
        return torch.from_numpy(episode.rgb[: episode.num_steps, 0])

    def observe(self, obs: np.ndarray) -> np.ndarray:
        return obs


class PolicyObservation(gym.ObservationWrapper):
    """The real twin's observation as one step of the policy's input: ``{"frame": [*shape], "state": [P]}``.

    Args:
        env: the twin (of the encoder's ``obs_mode``), unwrapped or wrapped.
        encoder: what makes the frame input.
        dims: the state dims every head gets (the twin's ``last_state``, float32).
    """

    def __init__(self, env: gym.Env, encoder: Encoder, dims: list[int]) -> None:
        super().__init__(encoder.wrap(env))
        self.encoder, self.dims = encoder, dims
        low, high = (0, 255) if encoder.dtype == np.uint8 else (-np.inf, np.inf)
        self.observation_space = gym.spaces.Dict({
            "frame": gym.spaces.Box(low, high, encoder.shape, encoder.dtype),
            "state": gym.spaces.Box(-np.inf, np.inf, (len(dims),), np.float32)})

    def observation(self, observation: Any) -> dict[str, np.ndarray]:
        return {"frame": self.encoder.observe(observation),
                "state": self.env.unwrapped.last_state[self.dims].astype(np.float32)}


# --- the network


@dataclass(frozen=True)
class PolicyConfig:
    """The policy network's size.

    Attributes:
        head: ``"mlp"`` (the H steps' inputs concatenated) or ``"transformer"`` (a causal transformer over them, an
            action per step, the paper's BC-transformer).
        history: H, the steps the head reads, the current one included (>= 1).
        width: hidden width of the MLP, model width of the transformer.
        layers: hidden layers of the MLP, blocks of the transformer.
        attention_heads: of the transformer; must divide ``width``.
        cnn_features: features per image of the CNN (image inputs only).
    """

    head: Literal["mlp", "transformer"] = "mlp"
    history: int = 1
    width: int = 256
    layers: int = 2
    attention_heads: int = 4
    cnn_features: int = 256

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if min(self.history, self.width, self.layers, self.attention_heads, self.cnn_features) < 1:
            raise ValueError(f"history, width, layers, attention_heads and cnn_features must be >= 1: {self}")
        if self.head == "transformer" and self.width % self.attention_heads:
            raise ValueError(f"attention_heads ({self.attention_heads}) must divide width ({self.width})")


@dataclass(frozen=True)
class PolicyInputs:
    """What the policy reads per step and what it outputs.

    Attributes:
        frame: one step's frame input: ``(E,)`` features, or ``(h, w, 3)`` a uint8 image (through a CNN).
        state_dim: P, the state inputs (0: none).
        action_dim: D.
    """

    frame: tuple[int, ...]
    state_dim: int
    action_dim: int

    def __post_init__(self) -> None:
        if len(self.frame) not in (1, 3) or min(self.frame) < 1 or self.state_dim < 0 or self.action_dim < 1:
            raise ValueError(f"need frame (E,) or (h, w, 3), state_dim >= 0 and action_dim >= 1: {self}")

    @property
    def image(self) -> bool:
        """Whether the frame input is an image."""
        return len(self.frame) == 3


class BCPolicy(nn.Module):
    """a_t = policy(x_{t-H+1..t}, s_{t-H+1..t}): actions from the last H steps' frame inputs x and states s.

    Features and states are standardised by the training data's statistics (buffers set by :meth:`fit_inputs`);
    images are scaled to [0, 1] and go through SB3's ``NatureCNN``. Outputs are unbounded; :meth:`act` clips them.

    Args:
        config: the network's size.
        inputs: what it reads and outputs.
    """

    def __init__(self, config: PolicyConfig, inputs: PolicyInputs) -> None:
        super().__init__()
        self.config, self.inputs = config, inputs
        H, P, D = config.history, inputs.state_dim, inputs.action_dim
        if inputs.image:
            h, w, _ = inputs.frame
            self.cnn = NatureCNN(gym.spaces.Box(0, 255, (3, h, w), np.uint8), config.cnn_features)
            frame_dim = config.cnn_features
        else:
            self.cnn, frame_dim = None, inputs.frame[0]
            self.register_buffer("frame_mean", torch.zeros(frame_dim))
            self.register_buffer("frame_std", torch.ones(frame_dim))
        self.register_buffer("state_mean", torch.zeros(P))
        self.register_buffer("state_std", torch.ones(P))
        step_dim, W = frame_dim + P, config.width
        if config.head == "mlp":
            layers: list[nn.Module] = []
            for i in range(config.layers):
                layers += [nn.Linear(H * step_dim if i == 0 else W, W), nn.ReLU()]
            self.mlp = nn.Sequential(*layers, nn.Linear(W, D))
        else:
            self.embed = nn.Linear(step_dim, W)
            self.position = nn.Parameter(torch.randn(H, W) * 0.02)
            block = nn.TransformerEncoderLayer(W, config.attention_heads, 4 * W, dropout=0.0, batch_first=True,
                                               norm_first=True)
            self.blocks = nn.TransformerEncoder(block, config.layers, enable_nested_tensor=False)
            self.out = nn.Sequential(nn.LayerNorm(W), nn.Linear(W, D))
            self.register_buffer("causal", nn.Transformer.generate_square_subsequent_mask(H), persistent=False)

    @torch.no_grad()
    def fit_inputs(self, frames: Tensor, states: Tensor, min_std: float = 1e-3) -> BCPolicy:
        """Set the standardisation from training inputs ``frames [N, E]`` (features; images are not read) and
        ``states [N, P]``, each std floored at ``min_std``; returns self."""
        if not self.inputs.image:
            self.frame_mean.copy_(frames.float().mean(0))
            self.frame_std.copy_(frames.float().std(0).clamp_min(min_std))
        if self.inputs.state_dim:
            self.state_mean.copy_(states.mean(0))
            self.state_std.copy_(states.std(0).clamp_min(min_std))
        return self

    def forward(self, frames: Tensor, states: Tensor) -> Tensor:
        """The actions ``[B, K, D]`` at the last K steps (K = H for the transformer, each from the steps up to it;
        K = 1 for the MLP).

        Args:
            frames: ``[B, H, E]`` features or ``[B, H, h, w, 3]`` uint8 images, oldest first.
            states: ``[B, H, P]`` state inputs.
        """
        B, H = frames.shape[:2]
        assert H == self.config.history, f"the policy reads {self.config.history} steps, got {H}"
        if self.cnn is not None:
            images = frames.flatten(0, 1).permute(0, 3, 1, 2).float() / 255  # [B H, 3, h, w]
            x = self.cnn(images).reshape(B, H, -1)  # [B, H, cnn_features]
        else:
            x = (frames.float() - self.frame_mean) / self.frame_std  # [B, H, E]
        s = (states.float() - self.state_mean) / self.state_std  # [B, H, P]
        x = torch.cat([x, s], dim=-1)  # [B, H, E + P]
        if self.config.head == "mlp":
            return self.mlp(x.flatten(1))[:, None]  # [B, 1, D]
        h = self.blocks(self.embed(x) + self.position, mask=self.causal, is_causal=True)  # [B, H, W]
        return self.out(h)  # [B, H, D]

    @torch.no_grad()
    def act(self, frames: Tensor, states: Tensor) -> Tensor:
        """The action now ``[B, D]``, clipped to [-1, 1]; arguments as :meth:`forward`'s."""
        return self(frames, states)[:, -1].clamp(-1, 1)


def bc_loss(policy: BCPolicy, frames: Tensor, states: Tensor, actions: Tensor) -> Tensor:
    """Mean squared error of the policy's actions against the demonstrated ``actions [B, H, D]`` (the action of
    each step of the windows ``frames [B, H, ...]``, ``states [B, H, P]``), over its K outputs."""
    predicted = policy(frames, states)  # [B, K, D]
    return (predicted - actions[:, -predicted.shape[1]:]).square().mean()


def save_policy(policy: BCPolicy, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write the policy's weights and config (and ``extra``, JSON-ready) to one safetensors file, atomically."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    meta = {"format_version": POLICY_FORMAT, "config": asdict(policy.config), "inputs": asdict(policy.inputs),
            "extra": extra or {}}
    return write_bytes_atomic(path, safetensors_bytes(tensors, metadata={"gwm_gym_bc": json.dumps(meta)}))


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[BCPolicy, dict[str, Any]]:
    """The policy saved by :func:`save_policy` at ``path``, in eval mode, and its ``extra``.

    Raises:
        ValueError: the file is not a policy of this format, or its config or weights do not fit (named).
    """
    path = Path(path)
    with safe_open(path, "pt") as f:
        raw = (f.metadata() or {}).get("gwm_gym_bc")
    if raw is None:
        raise ValueError(f"{path} is not a gwm-gym BC policy (no gwm_gym_bc metadata)")
    meta = json.loads(raw)
    if meta.get("format_version") != POLICY_FORMAT:
        raise ValueError(f"{path} has policy format {meta.get('format_version')}; this gwm_gym reads {POLICY_FORMAT}")
    policy = BCPolicy(from_json(PolicyConfig, meta["config"], "config"),
                      from_json(PolicyInputs, meta["inputs"], "inputs"))
    try:
        policy.load_state_dict(safetensors_load(path.read_bytes()))
    except RuntimeError as exc:  # missing, unexpected or misshapen tensors, each named
        raise ValueError(f"{path} does not fit its config: {exc}") from exc
    return policy.to(device).eval(), meta["extra"]
