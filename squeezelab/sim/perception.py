"""What a simulated person sees: the stream's flow as it was a perception delay ago."""

from __future__ import annotations

from collections import deque


class SeenFlow:
    """A short memory of the flow the person watched, sampled at the model's own rate."""

    def __init__(self, maxlen: int = 256) -> None:
        self._seen: deque[tuple[float, float]] = deque(maxlen=maxlen)

    def record(self, t: float, flow: float) -> None:
        self._seen.append((t, flow))

    def at(self, when: float) -> float:
        """The flow at time ``when``: the latest sample at or before it (0 before any)."""
        seen = 0.0
        for ts, q in reversed(self._seen):
            seen = q
            if ts <= when:
                break
        return seen
