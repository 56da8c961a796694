"""The simulated wrist camera's image.

The camera sits on the gripper and looks along the fingers at the inverted
bottle, its opening and the stream falling to the cup on the scale.  What a
policy can learn from is drawn physically:

* the **stream**: its width follows the jet's diameter (``Q = v A`` with the
  exit speed from the driving pressure), it necks down as it falls, and below
  a minimum flow it breaks up into drops whose spacing grows as the flow falls;
  nothing leaves below the yield pressure;
* the **bottle**: its silhouette is pressed in where the fingers squeeze it and
  bulges slightly beside them; the liquid inside (translucent) shows the fill;
* the **fingers** at the measured opening, and the puddle growing in the cup.

Per-trial lighting and per-frame sensor noise keep the policy honest.  The
drawing is vectorised numpy on the (small) image, sized from the config.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BG_TOP = np.array([58, 62, 70], np.float32)
BG_BOTTOM = np.array([96, 92, 86], np.float32)
BOTTLE = np.array([214, 208, 196], np.float32)
LIQUID = np.array([226, 168, 60], np.float32)
FINGER = np.array([40, 40, 46], np.float32)
PAD = np.array([150, 40, 36], np.float32)
CUP = np.array([170, 176, 184], np.float32)
STREAM = np.array([236, 178, 64], np.float32)


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Everything the image depends on, captured at exposure time (cheap to keep)."""

    t: float
    width_mm: float        # gripper opening
    squeeze_mm: float      # squeeze depth D - w (0 when not touching)
    orient: float          # 0 upright .. 1 inverted
    fill: float            # liquid fraction of the bottle volume
    flow_g_s: float        # leaving the opening now
    jet_speed: float       # m/s at the opening
    pan_g: float           # in the cup
    held: bool
    bubble: bool


class WristCameraRenderer:
    def __init__(self, height: int, width: int, bottle_diameter_mm: float, rng: np.random.Generator,
                 noise: float = 3.0, brightness_jitter: float = 0.06, orifice_mm: float = 2.4) -> None:
        self.h = height
        self.w = width
        self.rng = rng
        self.noise = noise
        self.brightness_jitter = brightness_jitter
        self.diameter = bottle_diameter_mm
        self.orifice = orifice_mm
        # Field of view: about 110 mm across at the bottle.
        self.mm_per_px = 110.0 / width
        self.xs = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) * self.mm_per_px   # mm from centre
        self.ys = (np.arange(height, dtype=np.float32) + 0.5) / height                       # 0 top .. 1 bottom
        grad = self.ys[:, None, None]
        self.background = (BG_TOP * (1 - grad) + BG_BOTTOM * grad) * np.ones((1, width, 1), np.float32)
        self.gain = 1.0
        self.offset_mm = 0.0
        self.new_trial()

    def new_trial(self) -> None:
        """New lighting and a slightly different grasp each trial."""
        self.gain = 1.0 + self.brightness_jitter * float(self.rng.uniform(-1, 1))
        self.offset_mm = float(self.rng.uniform(-1.5, 1.5))

    # Rows (fractions of the height) of the scene's parts
    BODY_TOP, FINGER_TOP, FINGER_BOTTOM, BODY_BOTTOM, TIP = 0.0, 0.14, 0.36, 0.48, 0.56
    CUP_TOP = 0.86

    def _soft(self, half_width: np.ndarray | float, centre: float = 0.0) -> np.ndarray:
        """Anti-aliased coverage (0..1) of a band |x - centre| < half_width, per pixel."""
        d = np.abs(self.xs - centre)
        if np.ndim(half_width):
            hw = np.asarray(half_width, np.float32)[:, None]
        else:
            hw = np.float32(half_width)
        return np.clip((hw - d) / self.mm_per_px + 0.5, 0.0, 1.0)

    def render(self, s: Snapshot) -> np.ndarray:
        img = self.background.copy()
        ys = self.ys
        cx = self.offset_mm
        inverted = s.orient > 0.5 and s.held

        # Cup on the scale, with the puddle
        cup_rows = ys >= self.CUP_TOP
        cup = self._soft(28.0, 0.0)[None, :] * cup_rows[:, None]
        img += (CUP - img) * cup[..., None]
        level = min(0.12, 0.004 * s.pan_g)
        puddle_rows = ys >= (1.0 - level)
        if level > 0:
            pud = self._soft(25.0, 0.0)[None, :] * puddle_rows[:, None]
            img += (LIQUID - img) * (0.85 * pud[..., None])

        if s.held:
            r = self.diameter / 2
            # Bottle silhouette: pressed in at the fingers, bulging a little beside them.
            half = np.full(self.h, r, np.float32)
            body = (ys >= self.BODY_TOP) & (ys < self.BODY_BOTTOM)
            f0, f1 = self.FINGER_TOP, self.FINGER_BOTTOM
            in_f = (ys >= f0) & (ys < f1)
            sq = s.squeeze_mm / 2
            bump = np.sin(np.clip((ys - f0) / (f1 - f0), 0, 1) * math.pi)
            half = np.where(in_f, r - sq * (0.55 + 0.45 * bump), half)
            near = (~in_f) & body & (np.abs(ys - (f0 + f1) / 2) < 0.2)
            half = np.where(near, r + 0.12 * sq, half)
            # Shoulder and nozzle taper towards the opening (bottom when inverted)
            taper = (ys >= self.BODY_BOTTOM) & (ys < self.TIP)
            frac = np.clip((ys - self.BODY_BOTTOM) / (self.TIP - self.BODY_BOTTOM), 0, 1)
            half = np.where(taper, r * (1 - frac) + 2.0 * frac, half)
            half = np.where(body | taper, half, 0.0)
            cover = self._soft(half, cx)
            img += (BOTTLE - img) * (0.8 * cover[..., None])
            # Liquid inside: settled at the cap when inverted
            if s.fill > 0:
                depth = min(1.0, s.fill * 1.25) * (self.TIP - self.BODY_TOP)
                top = self.TIP - depth if inverted else self.BODY_TOP
                bottom = self.TIP if inverted else self.BODY_TOP + depth
                rows = (ys >= top) & (ys < bottom)
                liq = self._soft(np.maximum(half - 1.5, 0), cx) * rows[:, None]
                img += (LIQUID - img) * (0.55 * liq[..., None])
            # Fingers at the measured opening (outer blocks with a red tactile pad on one)
            rows = (ys >= f0 - 0.02) & (ys < f1 + 0.02)
            wf = s.width_mm / 2
            for side, colour in ((-1, FINGER), (1, PAD)):
                c = cx + side * (wf + 5.0)
                m = self._soft(5.0, c)[None, :] * rows[:, None]
                img += (colour - img) * m[..., None]

        # The stream: a jet from the opening to the cup
        if inverted and s.flow_g_s > 0:
            q = s.flow_g_s * 1e-6                           # m^3/s (density ~1 g/mL)
            v0 = max(s.jet_speed, 0.05)
            r0 = math.sqrt(q / (math.pi * v0)) * 1000.0     # jet radius at the tip, mm
            rows = (ys >= self.TIP) & (ys < self.CUP_TOP)
            fall_mm = (ys - self.TIP) * 180.0 / (self.CUP_TOP - self.TIP)
            v = np.sqrt(v0 * v0 + 2 * 9.81 * np.maximum(fall_mm, 0) / 1000.0)
            radius = np.where(rows, r0 * np.sqrt(v0 / v), 0.0).astype(np.float32)
            if s.flow_g_s < 0.45:
                # Drips: the jet breaks up; drop spacing grows as the flow falls.
                spacing = 0.08 / max(s.flow_g_s, 0.02)
                phase = ((ys - self.TIP) / max(spacing, 1e-3) - s.t * 6.0) % 1.0
                radius = np.where(phase < 0.35, radius * 1.8, 0.0).astype(np.float32)
            if s.bubble:
                radius = radius * 0.6
            jet = self._soft(np.maximum(radius, 0.0), cx) * rows[:, None]
            img += (STREAM - img) * jet[..., None]

        img *= self.gain
        if self.noise > 0:
            img += self.rng.normal(0.0, self.noise, img.shape).astype(np.float32)
        return np.clip(img, 0, 255).astype(np.uint8)
