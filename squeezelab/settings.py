"""The base of every config section: strict pydantic models, the value types they share, ConfigError.

Every section -- the top-level ones in :mod:`squeezelab.config`, each driver's
own (``drivers/*_config.py``, ``squeezelab/sim/devices_config.py``) and the
simulator's (:mod:`squeezelab.sim.params`) -- derives from :class:`Strict`.
This module imports nothing of squeezelab, so a driver's config module can be
read without loading the rest of the program (or its SDK).
"""

from __future__ import annotations

from typing import Annotated, ClassVar

from pydantic import BaseModel, ConfigDict, Field


class ConfigError(ValueError):
    """A config problem, already phrased as one line for the operator."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)

    #: Settings a real device cannot be reached without.  They default to None ("not set"):
    #: a shipped config never names an address that might belong to somebody else's machine.
    REQUIRED: ClassVar[tuple[str, ...]] = ()

    def unset(self) -> list[str]:
        """The names in :attr:`REQUIRED` that this section leaves unset."""
        return [k for k in self.REQUIRED if getattr(self, k) in (None, "")]


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Span = tuple[float, float]
