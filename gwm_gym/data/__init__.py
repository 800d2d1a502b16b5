"""Episode datasets: collection from the real tasks, the on-disk format, loading, and training windows.

Reading needs only numpy and torch; the collection names (``collect``, ``CollectConfig``, ...) import the
MuJoCo capture stack on first use.
"""

from typing import Any

from gwm_gym.data.dataset import (
    Dataset,
    EpisodeCheck,
    Manifest,
    append_agent_episode,
    check_episode,
    open_dataset,
    verify_dataset,
)
from gwm_gym.data.episode import (
    AGENT_INDEX_START,
    FORMAT_VERSION,
    Behaviour,
    Episode,
    EpisodeRecord,
    load_episode,
    save_episode,
)
from gwm_gym.data.exploration import ExplorationConfig, plan_behaviour
from gwm_gym.data.runs import BehaviourRun, load_run, load_runs, save_run
from gwm_gym.data.sequences import SequenceDataset, episode_split

_COLLECTION_NAMES = ("CollectConfig", "ProtocolConfig", "collect", "episode_seeds", "record_episode",
                     "run_behaviour", "state_episodes")

__all__ = [
    "AGENT_INDEX_START",
    "BehaviourRun",
    "FORMAT_VERSION",
    "Behaviour",
    "Dataset",
    "Episode",
    "EpisodeCheck",
    "EpisodeRecord",
    "ExplorationConfig",
    "Manifest",
    "SequenceDataset",
    "append_agent_episode",
    "check_episode",
    "episode_split",
    "load_episode",
    "load_run",
    "load_runs",
    "open_dataset",
    "plan_behaviour",
    "save_episode",
    "save_run",
    "verify_dataset",
    *_COLLECTION_NAMES,
]


def __getattr__(name: str) -> Any:
    if name in _COLLECTION_NAMES:
        from gwm_gym.data import collection

        return getattr(collection, name)
    raise AttributeError(f"module 'gwm_gym.data' has no attribute {name!r}")
