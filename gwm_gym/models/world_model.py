"""The composed Gaussian World Model and its checkpoints (safetensors weights + a JSON config).

Dimensions: B batch, N Gaussians, M tokens, C latent channels, T context frames, A action history,
D action dimension, K start contexts in the bank, V cameras, H x W pixels.

Latents outside this module's :meth:`GaussianWorldModel.encode` / :meth:`decode` pair are always the
normalised ones the dynamics works in.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from gwm_gym import __version__
from gwm_gym.camera import Camera
from gwm_gym.data.scenes import SceneConfig
from gwm_gym.models.dit import DiT, DiTConfig
from gwm_gym.models.edm import Denoiser, EDMConfig, LatentNormalizer, sample
from gwm_gym.models.reward import RewardHead, RewardHeadConfig, RewardOutput
from gwm_gym.models.rollout import autoregressive_rollout
from gwm_gym.models.vae import GaussianVAE, GaussianVAEConfig
from gwm_gym.reconstruct import ReconstructConfig, Workspace
from gwm_gym.render import RenderConfig, RenderOutput, rasterize
from gwm_gym.splats import Gaussians

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


@dataclass(frozen=True)
class WorldModelConfig:
    """Everything needed to rebuild a world model (its weights aside).

    Attributes:
        task: the MetaWorld task the model was trained on.
        protocol: the capture protocol of its data (``gwm_gym.data.ProtocolConfig`` as a dict).
        scenes: how frames become scenes (reconstruction, N, rendering).
        vae: the Gaussian VAE. dit: the latent DiT. edm: diffusion training and sampling.
        reward: the reward and success head.
        residual: the diffusion models the change x_t+1 - x_t (normalised by its own dataset statistics), not
            x_t+1; copying the last frame is then the zero prediction. One training step of the DiT on reach-v3
            was 27x worse than copying in latent MSE after 250 steps when predicting x_t+1 directly.
        delta_context: the DiT sees its T context frames as the T - 1 normalised changes between consecutive
            frames followed by the last frame (see :meth:`GaussianWorldModel.dynamics_context`): the motion is
            then on the same unit scale as the target instead of a few percent of each token.
    """

    task: str
    protocol: dict[str, Any]
    scenes: SceneConfig = field(default_factory=SceneConfig)
    vae: GaussianVAEConfig = field(default_factory=GaussianVAEConfig)
    dit: DiTConfig | None = None
    edm: EDMConfig = field(default_factory=EDMConfig)
    reward: RewardHeadConfig | None = None
    residual: bool = True
    delta_context: bool = True

    def __post_init__(self) -> None:
        C, M = self.vae.latent_dim, self.vae.num_tokens
        if self.dit is None:
            object.__setattr__(self, "dit", DiTConfig(token_dim=C, num_tokens=M))
        if self.reward is None:
            object.__setattr__(self, "reward", RewardHeadConfig(token_dim=C, action_dim=self.dit.action_dim))
        if (self.dit.token_dim, self.dit.num_tokens, self.reward.token_dim) != (C, M, C):
            raise ValueError(f"dit and reward must use the VAE's tokens (M={M}, C={C}): {self.dit}, {self.reward}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldModelConfig:
        """Inverse of :meth:`to_dict` (nested configs rebuilt, tuples restored). Configs written before
        ``delta_context`` and the DiT's ``stack_context`` and ``stack_actions`` existed lack them and mean off."""
        scenes = dict(d["scenes"])
        recon = dict(scenes["reconstruct"])
        recon["workspace"] = Workspace(**{k: tuple(v) for k, v in recon["workspace"].items()})
        scenes["reconstruct"] = ReconstructConfig(**recon)
        scenes["render"] = RenderConfig(**scenes["render"])
        return cls(
            task=d["task"],
            protocol=d["protocol"],
            scenes=SceneConfig(**scenes),
            vae=GaussianVAEConfig(**d["vae"]),
            dit=DiTConfig(**{"stack_context": False, "stack_actions": False, **d["dit"]}),
            edm=EDMConfig(**d["edm"]),
            reward=RewardHeadConfig(**d["reward"]),
            residual=d["residual"],
            delta_context=d.get("delta_context", False),
        )


class GaussianWorldModel(nn.Module):
    """Encoder, dynamics, reward head and renderer of one task, with the task's static background.

    Args:
        config: the model's configuration.
        camera: the V capture cameras of the task.
        background: ``[V, H, W, 3]`` render of the static backdrop, composited behind every prediction.
        bank_size: K, start contexts held (filled by training, stored in the checkpoint): latents, anchors,
            past actions, previous reward, and the real policy-camera frame (the dream's appearance memory).
    """

    def __init__(self, config: WorldModelConfig, camera: Camera, background: Tensor, bank_size: int = 0) -> None:
        super().__init__()
        self.config = config
        self.vae = GaussianVAE(config.vae)
        self.normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.delta_normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.denoiser = Denoiser(DiT(config.dit), config.edm.sigma_data)
        self.reward_head = RewardHead(config.reward)
        T, A, D = config.dit.context_frames, config.dit.action_history, config.dit.action_dim
        M, C = config.vae.num_tokens, config.vae.latent_dim
        self.register_buffer("camera_K", camera.K.float().clone())
        self.register_buffer("camera_world_to_cam", camera.world_to_cam.float().clone())
        self.image_size = (camera.width, camera.height)
        self.register_buffer("background", background.float().clone())
        self.register_buffer("bank_latents", torch.zeros(bank_size, T, M, C))
        self.register_buffer("bank_anchors", torch.zeros(bank_size, M, 3))
        self.register_buffer("bank_actions", torch.zeros(bank_size, A - 1, D))
        self.register_buffer("bank_rewards", torch.zeros(bank_size))
        width, height = camera.width, camera.height
        self.register_buffer("bank_rgb", torch.zeros(bank_size, height, width, 3, dtype=torch.uint8))  # policy view

    @property
    def camera(self) -> Camera:
        """The capture cameras (float32, on the model's device)."""
        return Camera(self.camera_K, self.camera_world_to_cam, *self.image_size)

    def encode(self, foreground: Gaussians, anchors: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Foreground Gaussians -> ``(normalised latents [B, M, C], anchors [B, M, 3])`` (posterior means).

        Pass the anchors of an episode's first frame for every later frame of it, so token i stays in place.
        """
        encoding = self.vae.encode(foreground, anchors=anchors)
        return self.normalizer.normalize(encoding.mean), encoding.anchors

    def episode_anchors(self, foreground: Tensor) -> Tensor:
        """``[M, 3]`` FPS anchors of the first of an episode's packed foregrounds ``[F, N, 14]``, used for every
        frame of the episode (see :meth:`encode_frames`)."""
        return self.vae.anchors(Gaussians.unpack(foreground[:1]))[0]

    @torch.no_grad()
    def encode_frames(self, foreground: Tensor, anchors: Tensor, chunk: int = 64) -> Tensor:
        """Raw (unnormalised) posterior means ``[F, M, C]`` of one episode's packed foregrounds ``[F, N, 14]``,
        all encoded with the episode's ``anchors [M, 3]``, ``chunk`` frames at a time."""
        return torch.cat([self.vae.encode(Gaussians.unpack(part), anchors=anchors.expand(len(part), -1, -1)).mean
                          for part in foreground.split(chunk)])  # fmt: skip

    def decode(self, latents: Tensor) -> Gaussians:
        """Normalised latents ``[B, M, C]`` -> foreground Gaussians."""
        return self.vae.decode(self.normalizer.denormalize(latents))

    def render(self, foreground: Gaussians) -> RenderOutput:
        """The full frame of every capture camera: the foreground over the static background."""
        background = self.background.to(foreground.dtype).expand(foreground.batch_size, *self.background.shape)
        return rasterize(foreground, self.camera.to(foreground.device), background, self.config.scenes.render)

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

    def predict(self, context: Tensor, history: Tensor, anchors: Tensor, generator: torch.Generator) -> Tensor:
        """Sample the next frame's latents ``[B, M, C]`` from ``context [B, T, M, C]`` and ``history [B, A, D]``."""
        cond = {"positions": anchors} if self.config.dit.positions == "xyz" else {}
        sampled = sample(self.denoiser, tuple(context[:, 0].shape), self.config.edm, generator, device=context.device,
                         dtype=context.dtype, context=self.dynamics_context(context), actions=history, **cond)  # fmt: skip
        return self.to_frame(sampled, context[:, -1])

    def rollout(
        self, context: Tensor, actions: Tensor, past_actions: Tensor, anchors: Tensor, generator: torch.Generator
    ) -> Tensor:  # fmt: skip
        """Open-loop ``[B, H, M, C]`` from ``context [B, T, M, C]``, future ``actions [B, H, D]`` and
        ``past_actions [B, A - 1, D]``: :meth:`predict` stepped by :func:`~gwm_gym.models.rollout.autoregressive_rollout`."""
        return autoregressive_rollout(lambda window, history: self.predict(window, history, anchors, generator),
                                      context, actions, past_actions)  # fmt: skip

    def reward(
        self, latents: Tensor, actions: Tensor, previous_reward: Tensor, anchors: Tensor,
        state: tuple[Tensor, Tensor] | None = None,
    ) -> RewardOutput:  # fmt: skip
        """Reward and success of transitions; see :meth:`gwm_gym.models.reward.RewardHead.forward`."""
        return self.reward_head(latents, actions, previous_reward, anchors, state)

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write ``path/model.safetensors`` and ``path/config.json`` atomically (each via a temporary file)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        meta = {
            "format_version": FORMAT_VERSION,
            "package_version": __version__,
            "config": self.config.to_dict(),
            "image_size": list(self.image_size),
            "bank_size": int(self.bank_latents.shape[0]),
            **(extra or {}),
        }
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        _atomic(path / WEIGHTS_FILE, lambda tmp: save_file(tensors, tmp, metadata={"format_version": str(FORMAT_VERSION)}))
        _atomic(path / CONFIG_FILE, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1, default=_jsonable)))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> GaussianWorldModel:
        """Rebuild a model from a checkpoint directory written by :meth:`save`.

        Raises:
            FileNotFoundError: the directory or one of its two files is missing.
            ValueError: the config is corrupt or of another format version, the weights file is corrupt, or
                tensors are missing, unexpected or of the wrong shape (the message names them).
        """
        path = Path(path)
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (path / name).is_file():
                raise FileNotFoundError(f"{path} is not a gwm-gym checkpoint: {name} is missing")
        try:
            meta = json.loads((path / CONFIG_FILE).read_text())
            version = meta["format_version"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path / CONFIG_FILE} is corrupt: {exc!r}") from exc
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{path} is a checkpoint of format version {version} (package {meta.get('package_version')}); "
                f"this gwm_gym ({__version__}) reads version {FORMAT_VERSION}"
            )
        try:
            tensors = load_file(path / WEIGHTS_FILE)
        except (SafetensorError, OSError, ValueError) as exc:
            raise ValueError(f"{path / WEIGHTS_FILE} is corrupt: {exc}") from exc
        try:
            config = WorldModelConfig.from_dict(meta["config"])
            width, height = meta["image_size"]
            camera = Camera(tensors["camera_K"], tensors["camera_world_to_cam"], width, height)
            model = cls(config, camera, tensors["background"], bank_size=int(meta["bank_size"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path} has an unusable config or misses core tensors: {exc!r}") from exc
        expected = model.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        wrong = sorted(k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape)
        if missing or unexpected or wrong:
            raise ValueError(
                f"{path / WEIGHTS_FILE} does not match its config: missing {missing}, unexpected {unexpected}, "
                f"wrong shape {wrong}"
            )
        model.load_state_dict(tensors)
        model.meta = meta
        return model.to(device).eval()


def _atomic(path: Path, write: Any) -> None:
    """Call ``write(tmp_path)`` then move the temporary file onto ``path``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; checkpoints are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(value: Any) -> Any:
    """JSON fallback for dataclasses and paths inside ``extra``."""
    if is_dataclass(value):
        return {f.name: getattr(value, f.name) for f in fields(value)}
    return str(value)
