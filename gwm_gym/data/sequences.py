"""Fixed-length training windows over the episodes of a dataset, split by episode.

Dimensions: L = context + horizon frames per window, C cameras, H x W pixels, A action dims, S state dims.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from gwm_gym.data.dataset import open_dataset
from gwm_gym.data.episode import EpisodeRecord, read_arrays

Split = Literal["train", "val"]
_WINDOW_KEYS = ("rgb", "depth", "action", "reward", "success", "obs")


def episode_split(task: str, index: int, val_fraction: float, seed: int = 0) -> Split:
    """Which split an episode belongs to.

    Each episode draws one uniform number from ``(seed, task, index)`` and goes to ``"val"`` when it falls
    below ``val_fraction``. The choice depends on nothing else, so appending episodes to a dataset never
    moves an episode from one split to the other; the val share is ``val_fraction`` on average.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    word = np.random.SeedSequence([seed, zlib.crc32(task.encode()), index]).generate_state(1, np.uint64)[0]
    return "val" if int(word) / 2.0**64 < val_fraction else "train"


class SequenceDataset(torch.utils.data.Dataset):
    """Windows of ``context + horizon`` consecutive frames with the actions between them.

    Item ``i`` is a dict of tensors for frames ``start .. start + L - 1`` of one episode:

    - ``rgb`` ``[L, C, H, W, 3]`` uint8, ``depth`` ``[L, C, H, W]`` float32 metres,
      ``obs`` ``[L, S]`` float32 the task's flat state with goal;
    - ``action`` ``[L - 1, A]`` float32: action ``k`` leads from frame ``k`` to frame ``k + 1``;
    - ``reward`` ``[L - 1]`` float32, ``success`` ``[L - 1]`` bool of those transitions;
    - ``episode`` (position in the manifest) and ``start`` (first frame), int64 scalars.

    Every start from 0 to F - L of each episode of the split (collected and agent episodes alike) is one
    item. Decompressed episodes are kept in memory (only the arrays above, not the simulator state), so after
    the first pass reading a window is a slice; ``max_cached_episodes`` bounds that memory (least recently
    used go first).

    Args:
        root: dataset directory written by :func:`gwm_gym.data.collect`.
        context: frames the model conditions on, >= 1.
        horizon: frames it predicts, >= 1.
        split: ``"train"`` or ``"val"``; see :func:`episode_split`.
        val_fraction: expected share of episodes in ``"val"``, in [0, 1].
        seed: seed of the split.
        max_cached_episodes: None keeps every episode of the split once read.

    Raises:
        ValueError: bad arguments, or no episode of the split is long enough for one window.
    """

    def __init__(
        self,
        root: str | Path,
        context: int = 2,
        horizon: int = 8,
        split: Split = "train",
        val_fraction: float = 0.1,
        seed: int = 0,
        max_cached_episodes: int | None = None,
    ) -> None:
        if context < 1 or horizon < 1:
            raise ValueError(f"context and horizon must be >= 1, got context={context}, horizon={horizon}")
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if max_cached_episodes is not None and max_cached_episodes < 1:
            raise ValueError(f"max_cached_episodes must be None or >= 1, got {max_cached_episodes}")
        self.dataset = open_dataset(root)
        self.context, self.horizon, self.split = context, horizon, split
        self.window = context + horizon
        self.episodes = [
            i
            for i, r in enumerate(self.dataset.records)
            if episode_split(r.task, r.index, val_fraction, seed) == split
        ]
        starts = [
            np.stack([np.full(n, i), np.arange(n)], axis=1)
            for i in self.episodes
            if (n := self.dataset.records[i].steps + 1 - self.window + 1) > 0
        ]
        if not starts:
            raise ValueError(
                f"split {split!r} of {root} has {len(self.episodes)} episode(s) and none has {self.window} frames "
                f"(context {context} + horizon {horizon}); collect more or longer episodes, or change val_fraction"
            )
        self._index = np.concatenate(starts).astype(np.int64)  # [N, 2]: (episode, start)
        self._max_cached = max_cached_episodes
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    @property
    def records(self) -> list[EpisodeRecord]:
        """Manifest records of the episodes in this split."""
        return [self.dataset.records[i] for i in self.episodes]

    def __len__(self) -> int:
        return len(self._index)

    def _arrays(self, episode: int) -> dict[str, np.ndarray]:
        if episode in self._cache:
            self._cache.move_to_end(episode)
            return self._cache[episode]
        arrays = read_arrays(self.dataset.path(episode), _WINDOW_KEYS)
        self._cache[episode] = arrays
        if self._max_cached is not None and len(self._cache) > self._max_cached:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        episode, start = (int(x) for x in self._index[i])
        arrays = self._arrays(episode)
        frames, steps = slice(start, start + self.window), slice(start, start + self.window - 1)
        return {
            "rgb": torch.from_numpy(arrays["rgb"][frames].copy()),
            "depth": torch.from_numpy(arrays["depth"][frames].copy()),
            "obs": torch.from_numpy(arrays["obs"][frames].astype(np.float32)),
            "action": torch.from_numpy(arrays["action"][steps].copy()),
            "reward": torch.from_numpy(arrays["reward"][steps].copy()),
            "success": torch.from_numpy(arrays["success"][steps].copy()),
            "episode": torch.tensor(episode),
            "start": torch.tensor(start),
        }
