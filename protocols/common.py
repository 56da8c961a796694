"""Steps that more than one protocol takes: reading the resting pressure, the empty-bottle check."""

from __future__ import annotations

import logging
import math

import numpy as np

from squeezelab.clock import Clock
from squeezelab.devices import Stream

log = logging.getLogger(__name__)


async def mean_pressure(clock: Clock, stream: Stream[float], seconds: float) -> float:
    """Mean of the pressure notifications that arrive within ``seconds`` (NaN if none).

    Uses the stream's history, so it must not run while a recorder drains it
    (it is called between trials)."""
    stream.drain()
    await clock.sleep(seconds)
    seen = [s.value for s in stream.drain()]
    return float(np.mean(seen)) if seen else math.nan


def bottle_is_empty(p_inverted: float, p_upright: float, threshold_pa: float) -> tuple[bool, str]:
    """The paper's refill check: liquid left in the bottle adds its head to the
    pressure read upside down; equal readings (within ``threshold_pa``) mean empty."""
    head = p_inverted - p_upright
    message = f"inverted - upright = {head:.0f} Pa"
    return (not math.isfinite(head) or head < threshold_pa), message
