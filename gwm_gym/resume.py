"""Which settings of a stored run a resume may change, declared once on the run's config class.

A resumable job (``gwm-gym train``, ``finetune``, ``agent``, ``mbpo``) stores its config and refuses to continue
under other settings (:func:`~gwm_gym.config_json.check_same_run`), except those that change where the run lives
or how fast it goes, not what it learns. The config class names those with :func:`resume_free`, and every check
reads them back with :func:`resume_free_fields`, so the list lives beside the fields it names.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, is_dataclass
from typing import Any, TypeVar

ConfigClass = TypeVar("ConfigClass", bound=type)

_ATTRIBUTE = "_resume_free"
"""the class attribute that holds a config class's declared names"""


def resume_free(*names: str) -> Callable[[ConfigClass], ConfigClass]:
    """Class decorator declaring the fields of a config dataclass that a resume of its run may change.

    Args:
        names: field names of the decorated dataclass.

    Raises:
        TypeError: the decorated class is no dataclass (put the decorator above ``@dataclass``) or lacks a field
            of ``names``; the message names them.

    Example:
        >>> from dataclasses import dataclass
        >>> @resume_free("out", "progress")
        ... @dataclass
        ... class RunConfig:
        ...     steps: int = 10
        ...     out: str = "runs/x"
        ...     progress: bool = True
        >>> resume_free_fields(RunConfig())
        ('out', 'progress')
    """

    def declare(cls: ConfigClass) -> ConfigClass:
        if not is_dataclass(cls):
            raise TypeError(f"resume_free declares fields of a dataclass; put it above @dataclass on {cls.__name__}")
        known = [f.name for f in fields(cls)]
        unknown = [name for name in names if name not in known]
        if unknown:
            raise TypeError(f"{cls.__name__} has no fields {unknown} to declare resume-free (fields: {known})")
        setattr(cls, _ATTRIBUTE, tuple(names))
        return cls

    return declare


def resume_free_fields(config: Any) -> tuple[str, ...]:
    """The fields that ``config`` (a config dataclass or its class) declared resume-free with :func:`resume_free`.

    Raises:
        TypeError: its class declared none (every resumable config says which of its settings may change).
    """
    cls = config if isinstance(config, type) else type(config)
    names = getattr(cls, _ATTRIBUTE, None)
    if names is None:
        raise TypeError(f"{cls.__name__} declares no resume-free fields; decorate it with @resume_free(...)")
    return names
