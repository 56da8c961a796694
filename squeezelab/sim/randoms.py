"""Scalar random numbers drawn in blocks, for the simulator's hot loops.

Used by the bottle world (:mod:`squeezelab.sim.physics`), the engine's device
streams (:mod:`squeezelab.sim.engine`) and the operator and hand models; it
depends on nothing of squeezelab, so none of them depends on another for it.
"""

from __future__ import annotations

import numpy as np


class Randoms:
    """Scalar random numbers drawn in blocks from one numpy Generator.

    A single draw from numpy costs about a microsecond of call overhead; the
    simulator draws hundreds of thousands per trial, so it takes them from
    pre-drawn blocks.  ``gen`` is the Generator itself, for array draws.
    """

    def __init__(self, gen: np.random.Generator, block: int = 2048) -> None:
        self.gen = gen
        self.block = block
        self._normals: list[float] = []
        self._uniforms: list[float] = []

    def normal(self) -> float:
        if not self._normals:
            self._normals = self.gen.standard_normal(self.block).tolist()
        return self._normals.pop()

    def random(self) -> float:
        if not self._uniforms:
            self._uniforms = self.gen.random(self.block).tolist()
        return self._uniforms.pop()

    def uniform(self, lo: float = 0.0, hi: float = 1.0) -> float:
        return lo + (hi - lo) * self.random()

    def choice(self, weights: tuple[float, ...]) -> int:
        """An index drawn with probability proportional to ``weights``."""
        total = sum(weights)
        x = self.uniform(0.0, total)
        for i, w in enumerate(weights):
            if x < w:
                return i
            x -= w
        return len(weights) - 1
