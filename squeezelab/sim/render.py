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
    """Draws the wrist camera's view; every part is blended only inside its own box."""

    # Rows (fractions of the height) of the scene's parts
    BODY_TOP, FINGER_TOP, FINGER_BOTTOM, BODY_BOTTOM, TIP = 0.0, 0.14, 0.36, 0.48, 0.56
    CUP_TOP = 0.86
    NOISE_BANK = 8

    def __init__(self, height: int, width: int, bottle_diameter_mm: float, rng: np.random.Generator,
                 noise: float = 3.0, brightness_jitter: float = 0.06, orifice_mm: float = 2.4) -> None:
        self.h = height
        self.w = width
        self.rng = rng
        self.noise = noise
        self.brightness_jitter = brightness_jitter
        self.diameter = bottle_diameter_mm
        self.orifice = orifice_mm
        # Field of view: about 80 mm across at the bottle.
        self.mm_per_px = 80.0 / width
        self.xs = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) * self.mm_per_px   # mm from centre
        self.ys = (np.arange(height, dtype=np.float32) + 0.5) / height                       # 0 top .. 1 bottom
        self._row = lambda frac: int(round(frac * height))
        grad = self.ys[:, None, None]
        base = (BG_TOP * (1 - grad) + BG_BOTTOM * grad) * np.ones((1, width, 1), np.float32)
        # The cup on the scale never moves: draw it into the background once.
        c0 = self._row(self.CUP_TOP)
        cup = self._soft(28.0, 0.0)[None, :]
        base[c0:] += (CUP - base[c0:]) * cup[..., None]
        self.background = base
        # Precomputed per-row profile of the finger bump and the nozzle taper
        ys = self.ys
        f0, f1 = self.FINGER_TOP, self.FINGER_BOTTOM
        self._in_f = (ys >= f0) & (ys < f1)
        self._bump = np.sin(np.clip((ys - f0) / (f1 - f0), 0, 1) * math.pi).astype(np.float32)
        body = (ys >= self.BODY_TOP) & (ys < self.BODY_BOTTOM)
        self._near = (~self._in_f) & body & (np.abs(ys - (f0 + f1) / 2) < 0.2)
        self._taper = (ys >= self.BODY_BOTTOM) & (ys < self.TIP)
        self._taper_f = np.clip((ys - self.BODY_BOTTOM) / (self.TIP - self.BODY_BOTTOM), 0, 1).astype(np.float32)
        self._inside = body | self._taper
        t0, t1 = self._row(self.TIP), self._row(self.CUP_TOP)
        self._stream_rows = (t0, t1)
        fall_mm = (ys[t0:t1] - self.TIP) * 180.0 / (self.CUP_TOP - self.TIP)
        self._fall_m = np.maximum(fall_mm, 0).astype(np.float32) / 1000.0
        self._stream_y = ys[t0:t1]
        self.gain = 1.0
        self.offset_mm = 0.0
        self._noise_bank = np.zeros((1, height, width, 3), np.float32)
        self.new_trial()

    def new_trial(self) -> None:
        """New lighting, a slightly different grasp, fresh sensor noise each trial."""
        self.gain = 1.0 + self.brightness_jitter * float(self.rng.uniform(-1, 1))
        self.offset_mm = float(self.rng.uniform(-1.5, 1.5))
        if self.noise > 0:
            self._noise_bank = self.rng.normal(0.0, self.noise, (self.NOISE_BANK, self.h, self.w, 3)).astype(np.float32)

    def _soft(self, half_width, centre: float = 0.0, cols: slice = slice(None)) -> np.ndarray:
        """Anti-aliased coverage (0..1) of the band |x - centre| < half_width (per row if an array)."""
        d = np.abs(self.xs[cols] - centre)
        hw = np.asarray(half_width, np.float32)
        if hw.ndim:
            hw = hw[:, None]
        a = (hw - d) * np.float32(1.0 / self.mm_per_px)
        a += 0.5
        np.maximum(a, 0.0, out=a)
        np.minimum(a, 1.0, out=a)
        return a

    def _cols(self, centre: float, half_mm: float) -> slice:
        """The pixel columns that a band of ``half_mm`` around ``centre`` can touch."""
        c = (centre / self.mm_per_px) + self.w / 2
        r = half_mm / self.mm_per_px + 2
        return slice(max(0, int(c - r)), min(self.w, int(math.ceil(c + r)) + 1))

    @staticmethod
    def _blend(region: np.ndarray, colour: np.ndarray, alpha: np.ndarray) -> None:
        region += (colour - region) * alpha[..., None]

    def render(self, s: Snapshot) -> np.ndarray:
        img = self.background.copy()
        h = self.h
        cx = self.offset_mm
        inverted = s.orient > 0.5 and s.held

        # The puddle in the cup
        level = min(0.12, 0.004 * s.pan_g)
        if level > 0:
            r0 = min(h - 1, int(round((1.0 - level) * h)))
            cols = self._cols(0.0, 25.0)
            pud = self._soft(25.0, 0.0, cols)[None, :]          # the same in every row
            self._blend(img[r0:, cols], LIQUID, 0.85 * pud)

        if s.held:
            r = self.diameter / 2
            sq = s.squeeze_mm / 2
            half = np.where(self._in_f, r - sq * (0.55 + 0.45 * self._bump), r)
            half = np.where(self._near, r + 0.12 * sq, half)
            half = np.where(self._taper, r * (1 - self._taper_f) + 2.0 * self._taper_f, half)
            half = np.where(self._inside, half, 0.0).astype(np.float32)
            rows = slice(0, self._row(self.TIP))
            cols = self._cols(cx, r * 1.15)
            cover = self._soft(half[rows], cx, cols)
            self._blend(img[rows, cols], BOTTLE, 0.8 * cover)
            # Liquid inside: settled at the cap when inverted
            if s.fill > 0:
                depth = min(1.0, s.fill * 1.25) * (self.TIP - self.BODY_TOP)
                top = self.TIP - depth if inverted else self.BODY_TOP
                bottom = self.TIP if inverted else self.BODY_TOP + depth
                lr = slice(self._row(top), self._row(bottom))
                if lr.stop > lr.start:
                    liq = self._soft(np.maximum(half[lr] - 1.5, 0), cx, cols)
                    self._blend(img[lr, cols], LIQUID, 0.55 * liq)
            # Fingers at the measured opening (a red tactile pad on one)
            fr = slice(self._row(self.FINGER_TOP - 0.02), self._row(self.FINGER_BOTTOM + 0.02))
            wf = s.width_mm / 2
            for side, colour in ((-1, FINGER), (1, PAD)):
                c = cx + side * (wf + 5.0)
                fc = self._cols(c, 5.0)
                self._blend(img[fr, fc], colour, self._soft(5.0, c, fc)[None, :])

        # The stream: a jet from the opening to the cup.  It leaves the nozzle at the
        # nozzle's diameter with the mean speed Q / A, then necks down as gravity
        # speeds it up (continuity: r = sqrt(Q / (pi v))) -- so lower down its width
        # grows as the square root of the flow.
        if inverted and s.flow_g_s > 0:
            q = s.flow_g_s * 1e-6                           # m^3/s (density ~1 g/mL)
            r_o = self.orifice / 2000.0                     # m
            v0 = q / (math.pi * r_o * r_o)
            v = np.sqrt(v0 * v0 + 2 * 9.81 * self._fall_m)
            radius = np.sqrt(q / (math.pi * v)) * 1000.0    # mm
            if s.flow_g_s < 0.45:
                # Drips: the jet breaks up; drop spacing grows as the flow falls.
                spacing = 0.08 / max(s.flow_g_s, 0.02)
                phase = ((self._stream_y - self.TIP) / max(spacing, 1e-3) - s.t * 6.0) % 1.0
                radius = np.where(phase < 0.35, radius * 1.8, 0.0)
            if s.bubble:
                radius = radius * 0.6
            t0, t1 = self._stream_rows
            cols = self._cols(cx, float(radius.max()) if len(radius) else 0.0)
            jet = self._soft(radius.astype(np.float32), cx, cols)
            self._blend(img[t0:t1, cols], STREAM, jet)

        if self.noise > 0:
            img += self._noise_bank[int(self.rng.integers(self.NOISE_BANK))]
        img *= self.gain
        np.maximum(img, 0.0, out=img)
        np.minimum(img, 255.0, out=img)
        return img.astype(np.uint8)
