"""The passive car as a controller family (u = 0), with the chapter's model-based observer open loop."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from ..model import Poles, pytree_dataclass
from .chapter import _Chapter

__all__ = ["Passive"]


@pytree_dataclass
class Passive(_Chapter):
    """The passive car (u = 0); the model-based observer of ``poles`` runs open loop for its estimates."""

    poles: Any = None
    m: int = dataclasses.field(default=4, metadata=dict(static=True))
    scheme: ClassVar[str] = "passive"

    def __post_init__(self) -> None:
        if self.poles is None:
            object.__setattr__(self, "poles", Poles.paper())
