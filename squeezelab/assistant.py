"""Who refills bottles: the simulator on the simulated rig, a person on the real one.

The protocol asks the :class:`Assistant` and never asks whether the rig is
simulated: on the simulated rig the assistant refills the simulated bottle at
once; on the real rig it prompts the operator in the terminal and waits.
(Who squeezes the bottle by hand in the manual trials is a device, the rig's
:class:`~squeezelab.devices.Hand`.)
"""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from typing import Any, Callable


class Assistant(ABC):
    @abstractmethod
    async def refill(self, bottle: int) -> None:
        """Refill the bottle standing in the holder; return when it is back."""


class SimAssistant(Assistant):
    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self.refills = 0

    async def refill(self, bottle: int) -> None:
        self.engine.sync()
        self.engine.world.fill()
        self.refills += 1


class ConsoleAssistant(Assistant):
    """Prompts on the terminal; the answer is read in a thread so the loop keeps running."""

    def __init__(self, ask: Callable[[str], str] | None = None) -> None:
        self.ask = ask or input

    async def refill(self, bottle: int) -> None:
        await asyncio.to_thread(self.ask, f"Bottle {bottle} is empty and in the holder: refill it, then press Enter ")
