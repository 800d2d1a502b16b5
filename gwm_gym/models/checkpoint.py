"""World-model checkpoints: a directory of safetensors weights and a JSON config, their hash, and old configs' fields.

A checkpoint is ``model.safetensors`` and ``config.json`` (:data:`WEIGHTS_FILE`, :data:`CONFIG_FILE`). The config
records ``weights_sha256``, the hash of the weights in a canonical form (see :func:`state_dict_sha256`); loading
refuses weights that do not match it, NaN or inf weights, and malformed configs. It also records ``heads``, the model's
heads besides the VAE (``["dynamics", "reward", "state", "transition"]``; checkpoints trained before state heads existed
have neither of the last two and no ``heads`` entry, those trained before the state transition existed have no
``"transition"``). A config field added after checkpoints were written has its meaning when absent in
:data:`LEGACY_DEFAULTS`.

:class:`~gwm_gym.models.world_model.GaussianWorldModel`'s ``save`` and ``load`` are these functions; this module
knows the model through what it is handed (it imports nothing of ``world_model``, which imports it).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, fields, is_dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes
from torch import Tensor, nn

from gwm_gym import __version__
from gwm_gym.atomic import write_all_atomic
from gwm_gym.camera import Camera
from gwm_gym.config_json import check_json, from_json
from gwm_gym.models.guidance import GuidanceConfig

if TYPE_CHECKING:
    from gwm_gym.models.world_model import GaussianWorldModel
    from gwm_gym.models.world_model_config import WorldModelConfig

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"

LEGACY_DEFAULTS: dict[str, Any] = {"config.delta_context": False, "config.dit.stack_context": False,
                                   "config.dit.stack_actions": False, "config.state": None,
                                   "config.reward.state_dim": 0, "config.transition": None,
                                   "config.dit.state_dim": 0, "config.reward.latent_input": True,
                                   "config.transition.velocity_input": False, "config.transition.still_gate": False,
                                   "config.transition.loss_scale": "state", "config.tasks": (),
                                   "config.task_input": "embedding", "config.dit.num_tasks": 0,
                                   "config.reward.num_tasks": 0, "config.transition.num_tasks": 0,
                                   "config.dit.point_inputs": 0, "config.transition.ensemble": 1,
                                   "config.guidance": GuidanceConfig(), "config.vae.hand_tokens": 0,
                                   "config.vae.hand_radius": 0.05, "config.carry_hand": 0.0,
                                   "config.transition.hand_target": False, "config.edm.precision": "float32"}
"""What a config field lacking from a checkpoint written before the field existed means, by its path in
``config.json``; every other field must be present (a field added later gets its entry here)."""


def stored_tasks(config: Mapping[str, Any]) -> list[str]:
    """The tasks a checkpoint's stored ``config`` record covers: its ``tasks``, or the one ``task`` of a checkpoint
    written before models of several tasks (as :class:`~gwm_gym.models.world_model.WorldModelConfig` fills them)."""
    return list(config.get("tasks") or [config["task"]])


def task_episodes(record: list[int] | dict[str, list[int]], task: str) -> list[int]:
    """``task``'s episodes of a checkpoint's recorded ``training.train_episodes`` or ``.val_episodes`` (one list per
    task for a run of several, see :func:`gwm_gym.train.episode_record`)."""
    return record.get(task, []) if isinstance(record, dict) else record


def config_from_dict(config_class: type[WorldModelConfig], record: Any) -> WorldModelConfig:
    """``config_class`` (:class:`~gwm_gym.models.world_model.WorldModelConfig`) from its stored ``record``: nested
    configs rebuilt, tuples restored, every field checked against its annotated type and its config's own validation,
    a field older checkpoints lack read as :data:`LEGACY_DEFAULTS` says, and ``protocol`` checked against
    ``gwm_gym.data.ProtocolConfig``.

    Raises:
        ValueError: a field is missing, unknown, of the wrong type or out of range; the message names it by its path
            (``config.dit.width``).
    """
    # The capture stack this imports (about a second, once) is loaded by the envs that read the protocol anyway.
    from gwm_gym.data.collection import ProtocolConfig

    config = from_json(config_class, record, "config", LEGACY_DEFAULTS)
    return replace(config, protocol=asdict(from_json(ProtocolConfig, config.protocol, "config.protocol")))


def state_dict_sha256(tensors: Mapping[str, Tensor]) -> str:
    """SHA-256 (hex) of a state dict in a canonical form, independent of the file format and its metadata: for
    each tensor in name order, the JSON ``[name, dtype, shape]`` then its raw bytes (C order, little-endian as
    on every platform torch runs on), each part preceded by its 8-byte length."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        header = json.dumps([name, str(tensor.dtype).removeprefix("torch."), list(tensor.shape)]).encode()
        data = tensor.reshape(-1).view(torch.uint8).numpy()
        for part in (header, data):
            digest.update(len(part).to_bytes(8, "little"))
            digest.update(part)
    return digest.hexdigest()


class HashCache:
    """A module's :func:`state_dict_sha256`, computed once and kept while none of its tensors is replaced, moved or
    changed in place (torch's version counters; a write through ``Tensor.data`` bypasses them)."""

    def __init__(self) -> None:
        self._known: tuple[tuple, str] | None = None  # (tensor fingerprint, hash)

    def sha256(self, module: nn.Module) -> str:
        """The hash of ``module``'s current weights."""
        fingerprint = _fingerprint(module)
        if self._known is None or self._known[0] != fingerprint:
            self._known = (fingerprint, state_dict_sha256(module.state_dict()))
        return self._known[1]

    def remember(self, module: nn.Module, sha256: str) -> None:
        """Record ``sha256`` as the hash of ``module``'s weights as they are now (known from a save or a load)."""
        self._known = (_fingerprint(module), sha256)


def _fingerprint(module: nn.Module) -> tuple:
    """Identity and version of every tensor: it changes when one is replaced, moved or written in place."""
    return tuple((name, id(t), t.data_ptr(), t._version, t.dtype, t.device)
                 for name, t in module.state_dict(keep_vars=True).items())


def save_checkpoint(model: GaussianWorldModel, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
    """Write ``path/model.safetensors`` and ``path/config.json`` atomically, the config recording the weights'
    hash and the model's ``heads``; both are written before either replaces the checkpoint already there, so a failed
    save (a full disk) leaves that one whole. The hash is remembered by ``model.hash_cache``.

    Args:
        model: the model to save.
        path: the checkpoint directory (created if needed).
        extra: further JSON-ready entries of ``config.json`` (dataclasses and paths are converted).

    Returns:
        ``path`` as a Path.

    Raises:
        OSError: a file could not be written (named, with the cause); the previous checkpoint is left as it was.
    """
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    sha256 = state_dict_sha256(tensors)
    meta = {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "config": model.config.to_dict(),
        "image_size": list(model.image_size),
        "bank_size": int(model.bank_latents.shape[0]),
        "heads": model.heads,
        **(extra or {}),
        "weights_sha256": sha256,
    }
    weights = safetensors_bytes(tensors, metadata={"format_version": str(FORMAT_VERSION)})
    config = json.dumps(meta, indent=1, default=_jsonable).encode()
    write_all_atomic({path / WEIGHTS_FILE: lambda f: f.write(weights),
                      path / CONFIG_FILE: lambda f: f.write(config)})
    model.hash_cache.remember(model, sha256)
    return path


def load_checkpoint(model_class: type[GaussianWorldModel], path: str | os.PathLike,
                    device: str | torch.device = "cpu") -> GaussianWorldModel:
    """Rebuild a ``model_class`` (its config a ``model_class.config_class``) from a checkpoint directory written by
    :func:`save_checkpoint`, in eval mode on ``device``, with the checkpoint's ``config.json`` as ``model.meta``.

    Checkpoints written before ``weights_sha256`` was recorded load without the hash check.

    Raises:
        FileNotFoundError: the directory or one of its two files is missing.
        ValueError: the config is corrupt, of another format version or has a malformed field (named by its
            path); the weights file is corrupt, has tensors missing, unexpected or of the wrong shape, or NaN
            or inf values (the message names the tensors), or does not match the ``weights_sha256`` of its
            config (changed or corrupted).
    """
    path = Path(path)
    meta = _read_config(path)
    config, (width, height), bank_size, recorded_sha256 = _config_fields(path, meta, model_class.config_class)
    try:
        tensors = load_file(path / WEIGHTS_FILE)
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path / WEIGHTS_FILE} is corrupt: {exc}") from exc
    try:
        camera = Camera(tensors["camera_K"], tensors["camera_world_to_cam"], width, height)
        model = model_class(config, camera, tensors["background"], bank_size=bank_size)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} has an unusable config or misses core tensors: {exc!r}") from exc
    _check_tensors(path, model.state_dict(), tensors)
    model.load_state_dict(tensors)
    sha256 = state_dict_sha256(model.state_dict())
    if recorded_sha256 is not None and sha256 != recorded_sha256:
        raise ValueError(
            f"{path / WEIGHTS_FILE} does not match its config (changed or corrupted): its weights hash to "
            f"{sha256}, {CONFIG_FILE} records weights_sha256 {recorded_sha256}"
        )
    model.meta = meta
    model = model.to(device).eval()
    model.hash_cache.remember(model, sha256)
    return model


def _read_config(path: Path) -> dict[str, Any]:
    """The ``config.json`` of the checkpoint at ``path``, of this package's format version.

    Raises:
        FileNotFoundError: the directory or one of its two files is missing.
        ValueError: the config is not JSON, has no format version, or another one (the message says to upgrade
            gwm-gym where it is newer).
    """
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path} is not a gwm-gym checkpoint: {name} is missing")
    try:
        meta = json.loads((path / CONFIG_FILE).read_text())
        version = meta["format_version"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path / CONFIG_FILE} is corrupt: {exc!r}") from exc
    if version != FORMAT_VERSION:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        raise ValueError(
            f"{path} is a checkpoint of format version {version} (package {meta.get('package_version')}); "
            f"this gwm_gym ({__version__}) reads version {FORMAT_VERSION}"
            + ("; upgrade gwm-gym to load it" if newer else "")
        )
    return meta


def _config_fields(path: Path, meta: dict[str, Any], config_class: type[WorldModelConfig],
                   ) -> tuple[WorldModelConfig, tuple[int, int], int, str | None]:
    """``(config, (width, height), bank_size, weights_sha256 or None)`` of a checkpoint's ``meta``, each checked.

    Raises:
        ValueError: a field is malformed (named), or the recorded heads are not the config's.
    """
    try:
        config = config_class.from_dict(meta.get("config"))
        width, height = check_json(tuple[int, int], meta.get("image_size"), "image_size")
        bank_size = check_json(int, meta.get("bank_size"), "bank_size")
        recorded_sha256 = check_json(str | None, meta.get("weights_sha256"), "weights_sha256")
        heads = check_json(tuple[str, ...] | None, meta.get("heads"), "heads")  # None: written before heads were
        if min(width, height) < 1 or bank_size < 0:
            raise ValueError(f"need image_size >= 1 and bank_size >= 0, got {[width, height]}, {bank_size}")
        if heads is not None and list(heads) != config.heads:
            raise ValueError(f"heads {list(heads)} do not match the config's {config.heads}")
    except ValueError as exc:
        raise ValueError(f"{path / CONFIG_FILE} is malformed: {exc}") from exc
    return config, (width, height), bank_size, recorded_sha256


def _check_tensors(path: Path, expected: Mapping[str, Tensor], tensors: Mapping[str, Tensor]) -> None:
    """Refuse weights whose names or shapes are not the model's, or that hold NaN or inf values.

    Raises:
        ValueError: naming the tensors missing, unexpected, of the wrong shape, or not finite.
    """
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape)
    if missing or unexpected or wrong:
        raise ValueError(
            f"{path / WEIGHTS_FILE} does not match its config: missing {missing}, unexpected {unexpected}, "
            f"wrong shape {wrong}"
        )
    # A NaN or inf weight would load and then silently turn every dream into NaN observations.
    nonfinite = sorted(k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all())
    if nonfinite:
        raise ValueError(f"{path / WEIGHTS_FILE} holds NaN or inf values in {nonfinite}")


def _jsonable(value: Any) -> Any:
    """JSON fallback for dataclasses and paths inside ``extra``."""
    if is_dataclass(value):
        return {f.name: getattr(value, f.name) for f in fields(value)}
    return str(value)
