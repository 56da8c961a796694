"""The person who squeezes the instrumented bottle by hand (manual trials) on the real rig.

Each :class:`~squeezelab.devices.Instruction` of the manual protocol is printed
on the terminal and the person answers it with Enter; the answer is read in a
thread, so the event loop (and the pressure sensor) keeps running meanwhile.
A ``squeeze`` instruction is answered when the person starts squeezing (the
protocol records from then on); ``release`` (the run is over) is only printed.
"""

from __future__ import annotations

import asyncio
import sys
from typing import Callable

from squeezelab.clock import Clock
from squeezelab.devices import DeviceStatus, Hand, Instruction
from squeezelab.drivers.person_config import PersonHandConfig

#: Instructions that are only printed (nothing to wait for).
TOLD_ONLY = ("release",)


class PersonHand(Hand):
    driver = "person"

    def __init__(self, cfg: PersonHandConfig, clock: Clock, ask: Callable[[str], str] | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        super().__init__(clock)
        self.cfg = cfg
        self.ask = ask or input
        self.say = say or (lambda text: print(text, flush=True))
        self.told: list[Instruction] = []

    @property
    def where(self) -> str:
        return "this terminal"

    async def instruct(self, instruction: Instruction) -> None:
        self.told.append(instruction)
        if instruction.kind not in TOLD_ONLY:
            await asyncio.to_thread(self.ask, f"{instruction.text} -- press Enter when ready ")
        else:
            self.say(instruction.text)


async def probe(cfg: PersonHandConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """A person can answer only on a terminal."""
    tty = sys.stdin.isatty()
    return DeviceStatus(kind="hand", driver="person", where="this terminal", connected=tty,
                        detail="prompts here, answered with Enter" if tty else "stdin is not a terminal",
                        hint=None if tty else "run the manual trials from a terminal: the person answers with Enter")
