"""Learned models of the world model: the Gaussian VAE, the latent DiT, EDM diffusion, rollouts, the state head and
the state guidance of drawn frames."""

from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.dit import DiT, DiTConfig
from gwm_gym.models.edm import Denoiser, EDMConfig, LatentNormalizer, edm_loss, karras_sigmas, preconditioning, sample
from gwm_gym.models.guidance import GuidanceConfig, guide
from gwm_gym.models.rollout import autoregressive_rollout, dynamics_windows
from gwm_gym.models.state import StateHead, StateHeadConfig, position_errors
from gwm_gym.models.vae import (
    GaussianVAE,
    GaussianVAEConfig,
    VAEEncoding,
    VAELoss,
    VAELossConfig,
    fourier_embedding,
    vae_loss,
    valid_mask,
)

__all__ = [
    "DiT",
    "DiTConfig",
    "Denoiser",
    "EDMConfig",
    "GaussianVAE",
    "GaussianVAEConfig",
    "GuidanceConfig",
    "LatentNormalizer",
    "StateHead",
    "StateHeadConfig",
    "VAEEncoding",
    "VAELoss",
    "VAELossConfig",
    "autoregressive_rollout",
    "chamfer_distance",
    "dynamics_windows",
    "edm_loss",
    "fourier_embedding",
    "guide",
    "karras_sigmas",
    "position_errors",
    "preconditioning",
    "sample",
    "vae_loss",
    "valid_mask",
]
