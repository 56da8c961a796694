"""The MagTouch driver against a fake fingertip on a pty, and its calibration file format.

Expected forces are computed here, by hand, from the documented math
(docs in squeezelab.drivers.magtouch and .magtouch_calibration): counts x LSB
-> minus the baseline -> polynomial features -> ridge -> clamp -> reorder.
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from fakes.fake_magtouch import LSB, FakeFingertip, encode_frame
from squeezelab.clock import RealtimeClock
from squeezelab.drivers.magtouch_config import MagTouchConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import magtouch
from squeezelab.drivers import magtouch_calibration as mc
from squeezelab.drivers.magtouch import FRAME_LEN, FrameSync, MagTouch, Unwrapper

WAIT = 10.0
ORDER = [3, 2, 0, 1]
NOISE = [-2, -1, 0, 1]          # per-frame pattern during the baseline; mean -0.5 over any 4k frames


@pytest.fixture
def clock() -> RealtimeClock:
    return RealtimeClock()


# ---------------------------------------------------------------------------
# The documented math, written out by hand
# ---------------------------------------------------------------------------


def hand_forces(delta_counts: list[float], cal: dict, order: list[int] = ORDER) -> list[list[float]]:
    lsb = [0.150, 0.150, 0.242] * 4
    x = [delta_counts[i] * lsb[i] for i in range(12)]
    z = [(x[i] - cal["input_offset"][i]) / cal["input_scale"][i] for i in range(12)]
    phi = []
    for row in cal["exponents"]:
        term = 1.0
        for i in range(12):
            term *= z[i] ** row[i]
        phi.append(term)
    f = [sum(cal["coef"][k][j] * phi[j] for j in range(len(phi))) + cal["intercept"][k] for k in range(12)]
    taxels = []
    for t in range(4):
        fx, fy, fz = f[3 * t:3 * t + 3]
        taxels.append([min(5.0, max(-5.0, fx)), min(5.0, max(-5.0, fy)), min(0.0, max(-10.0, fz))])
    return [taxels[order[i]] for i in range(4)]


def poly_calibration(seed: int = 7) -> dict:
    """Bias + 12 linear terms + X0^2 + X0*Z3 + Y1^2, with seeded coefficients."""
    rng = np.random.default_rng(seed)
    exps = [[0] * 12] + [[int(i == j) for i in range(12)] for j in range(12)]
    sq = [0] * 12
    sq[0] = 2
    cross = [0] * 12
    cross[0] = cross[11] = 1
    y1 = [0] * 12
    y1[4] = 2
    exps += [sq, cross, y1]
    return {
        "exponents": exps,
        "coef": rng.normal(0.0, 2.0, (12, len(exps))).tolist(),
        "intercept": rng.normal(0.0, 0.2, 12).tolist(),
        "input_offset": rng.normal(0.0, 1.0, 12).tolist(),
        "input_scale": rng.uniform(50.0, 150.0, 12).tolist(),
    }


def write_cal(tmp_path: Path, cal: dict, name: str = "cal.npz") -> str:
    return str(mc.save(tmp_path / name, mc.MagTouchCalibration(
        exponents=np.array(cal["exponents"]), coef=np.array(cal["coef"]), intercept=np.array(cal["intercept"]),
        input_offset=np.array(cal["input_offset"]), input_scale=np.array(cal["input_scale"]))))


class Source:
    """What the fake fingertip measures: baseline counts plus noise, or a set delta."""

    def __init__(self, base: list[int]) -> None:
        self.base = np.array(base, np.int64)
        self.delta: np.ndarray | None = None
        self.i = 0

    def __call__(self) -> np.ndarray:
        self.i += 1
        if self.delta is None:
            return self.base + NOISE[self.i % 4]
        return self.base + self.delta


async def wait_for_forces(dev: MagTouch, clock: RealtimeClock, expected: np.ndarray) -> np.ndarray:
    def close() -> bool:
        s = dev.forces.latest()
        return s is not None and np.allclose(s.value, expected, atol=2e-4, rtol=1e-5)

    await clock.wait_until(close, WAIT)
    got = dev.forces.latest()
    assert got is not None
    return got.value


# ---------------------------------------------------------------------------
# Framing and overflow correction, byte-exact
# ---------------------------------------------------------------------------


def true_frames(n: int, base: list[int], seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array(base, np.int64) + rng.integers(-3, 4, 12) for _ in range(n)]


def stream_of(frames: list[np.ndarray]) -> bytes:
    return b"".join(encode_frame(f) for f in frames)


def test_frame_sync_from_every_offset_with_0xaa_in_the_data() -> None:
    # X1's count 0x5520 is sent as 0xAADF: its high byte is 0xAA in every frame.
    base = [300, 1200, 20000, 0x5520, 77, 5000, 9000, 123, 40000, 65000, 5, 3000]
    frames = true_frames(40, base)
    wire = stream_of(frames)
    for start in range(FRAME_LEN):
        sync = FrameSync()
        got, _ = sync.feed(wire[start:])
        assert len(got) >= 30, start
        want = [f % 65536 for f in frames[-len(got) - 1:-1]]   # the last frame waits for its successor
        assert all((g == w).all() for g, w in zip(got, want)), start


def test_frame_sync_recovers_from_corruption() -> None:
    base = [1000 + 300 * i for i in range(12)]
    frames = true_frames(60, base, seed=2)
    good = {tuple(int(v) for v in f % 65536) for f in frames}
    wire = bytearray()
    for i, f in enumerate(frames):
        b = bytearray(encode_frame(f))
        if i == 10:
            del b[7]                        # a byte lost
        if i == 20:
            b.insert(12, 0x55)              # a byte added
        if i == 30:
            b = b[:9]                       # a frame cut short
        if i == 40:
            b = bytearray(b"\xaa" * 30) + b # a burst of header bytes
        wire += b
    # The driver's two stages: framing, then the plausibility of the values.
    sync, unwrap = FrameSync(), Unwrapper()
    accepted, drops, implausible = [], [], 0
    for k in range(0, len(wire), 11):       # arbitrary chunking
        frames, d = sync.feed(bytes(wire[k:k + 11]), reference=unwrap.prev)
        drops += d
        for raw in frames:
            if unwrap(raw) is None:
                implausible += 1
            else:
                accepted.append(tuple(int(v) for v in raw))
    assert all(g in good for g in accepted)  # nothing corrupt gets through
    assert len(accepted) >= 60 - 4 * 3 - 2
    assert {d.reason for d in drops} == {"bad frame length", "resync"}
    assert implausible >= 1                  # the frame made of the 0xAA burst


def test_unwrapper_wraps_and_rejects() -> None:
    u = Unwrapper()
    seq = [65530, 65535, 3, 10, 2, 65533, 65500]
    out = [int(u(np.full(12, v, np.uint16))[0]) for v in seq]
    assert [o - out[0] for o in out] == [0, 5, 9, 16, 8, 3, -30]
    assert u.wraps == 2 * 12
    # One implausible frame is dropped ...
    assert u(np.full(12, 30000, np.uint16)) is None
    assert int(u(np.full(12, 65501, np.uint16))[0]) == out[-1] + 1
    # ... three in a row are a real change.
    assert u(np.full(12, 20000, np.uint16)) is None
    assert u(np.full(12, 20000, np.uint16)) is None
    assert u(np.full(12, 20000, np.uint16)) is not None
    assert u.reanchors == 1


# ---------------------------------------------------------------------------
# The driver on the wire
# ---------------------------------------------------------------------------


def tactile_cfg(port: str, calibration: str | None, **kw) -> MagTouchConfig:
    return MagTouchConfig(port=port, calibration=calibration, baseline_samples=kw.pop("baseline_samples", 40),
                       baseline_timeout_s=WAIT, **kw)


# Counts near both ends of the 16-bit range, and one that puts 0xAA in the data.
BASE = [2, -1, 65534, 0x5520, 1200, -400, 30000, 8000, 100, 65535, 0, 500]


@pytest.mark.realtime
async def test_forces_from_known_fields(clock: RealtimeClock, tmp_path: Path) -> None:
    cal = poly_calibration()
    src = Source(BASE)
    with FakeFingertip(rate_hz=200.0, counts=src) as fake:
        dev = MagTouch(tactile_cfg(fake.port, write_cal(tmp_path, cal)), clock)
        await dev.connect()
        try:
            # Baseline: mean of the first frames (noise pattern mean -0.5), modulo the wrap.
            assert dev.baseline is not None
            base_counts = dev.baseline / LSB
            assert np.allclose((base_counts - (np.array(BASE) - 0.5) + 32768) % 65536 - 32768, 0.0, atol=1e-6)
            rng = np.random.default_rng(3)
            clamped = inside = 0
            for _ in range(5):
                delta = rng.integers(-900, 900, 12)
                src.delta = delta
                expected = np.array(hand_forces([d + 0.5 for d in delta], cal), np.float32)
                got = await wait_for_forces(dev, clock, expected)
                np.testing.assert_allclose(got, expected, atol=2e-4, rtol=1e-5)
                assert got.shape == (4, 3) and got.dtype == np.float32
                clamped += int(np.isin(np.abs(expected[:, :2]), [5.0]).sum() + np.isin(expected[:, 2], [0.0, -10.0]).sum())
                inside += int((np.abs(expected[:, :2]) < 5.0).sum())
        finally:
            await dev.disconnect()
    assert clamped > 0 and inside > 0            # both the clamps and the model were exercised
    assert dev.forces.rate_hz() > 20.0


@pytest.mark.realtime
async def test_resync_after_corruption_on_the_wire(clock: RealtimeClock, tmp_path: Path) -> None:
    cal = mc.linear(0.01)
    path = str(mc.save(tmp_path / "lin.json", cal))
    src = Source(BASE)
    with FakeFingertip(rate_hz=200.0, counts=src) as fake:
        dev = MagTouch(tactile_cfg(fake.port, path), clock)
        await dev.connect()
        try:
            lin = {"exponents": cal.exponents.tolist(), "coef": cal.coef.tolist(), "intercept": [0.0] * 12,
                   "input_offset": [0.0] * 12, "input_scale": [1.0] * 12}
            drops0 = dev.forces.dropped
            good = encode_frame(np.array(BASE) + 100)
            corruption = [
                b"\xaa",                                   # a stray header
                good[:10],                                 # a truncated frame
                b"\x13\xaa\xaa\x00" * 9,                   # noise full of 0xAA
                good[:5] + b"\xaa" + good[5:],             # an extra 0xAA inside a frame
                encode_frame(np.array(BASE) + 30000),     # a well-formed frame with impossible values
            ]
            for i, junk in enumerate(corruption):
                delta = np.full(12, 10 * (i + 1) - 300)
                src.delta = delta
                expected = np.array(hand_forces([d + 0.5 for d in delta], lin), np.float32)
                await wait_for_forces(dev, clock, expected)
                seen = dev.forces.count
                fake.inject(junk)
                assert await clock.wait_until(lambda: dev.forces.count >= seen + 10, WAIT)
                got = await wait_for_forces(dev, clock, expected)
                np.testing.assert_allclose(got, expected, atol=2e-4)
        finally:
            await dev.disconnect()
    assert dev.forces.dropped >= drops0 + len(corruption)
    assert "resync" in dev.forces.drop_reasons
    assert "implausible jump" in dev.forces.drop_reasons
    assert dev._reader is None


@pytest.mark.realtime
async def test_overflow_correction_on_the_wire(clock: RealtimeClock, tmp_path: Path) -> None:
    """Counts travel 6000 LSB across the 16-bit wrap (slewing 1000 a frame): forces stay continuous."""
    path = str(mc.save(tmp_path / "lin.npz", mc.linear(0.002)))
    base = [65000, -200, 100, 0, 64000, 65535, 1, -1, 300, 65400, -50, 7]
    src = Source(base)
    with FakeFingertip(rate_hz=200.0, counts=src, max_step=1000) as fake:
        dev = MagTouch(tactile_cfg(fake.port, path), clock)
        await dev.connect()
        try:
            for delta in (3000, 6000, -2500, 0):
                src.delta = np.where(np.arange(12) % 2 == 0, delta, -delta)
                f = 0.002 * (src.delta + 0.5) * LSB
                f = f.reshape(4, 3)
                f[:, :2] = np.clip(f[:, :2], -5, 5)
                f[:, 2] = np.clip(f[:, 2], -10, 0)
                expected = f[ORDER].astype(np.float32)
                got = await wait_for_forces(dev, clock, expected)
                np.testing.assert_allclose(got, expected, atol=2e-4)
        finally:
            await dev.disconnect()
    assert dev._unwrap.wraps > 0
    assert dev.forces.drop_reasons.get("implausible jump", 0) == 0


@pytest.mark.realtime
async def test_refuses_without_a_usable_calibration(clock: RealtimeClock, tmp_path: Path) -> None:
    pickled = tmp_path / "model.npz"
    pickled.write_bytes(pickle.dumps({"coef": [1.0]}))
    with FakeFingertip(rate_hz=100.0) as fake:
        for calibration, words in ((None, "no calibration file"), (str(tmp_path / "missing.npz"), "no such"),
                                   (str(pickled), "pickled")):
            dev = MagTouch(tactile_cfg(fake.port, calibration), clock)
            with pytest.raises(DeviceError) as err:
                await dev.connect()
            assert words in str(err.value) and err.value.hint
            assert dev._reader is None and not dev.connected


@pytest.mark.realtime
async def test_probe(clock: RealtimeClock, tmp_path: Path) -> None:
    with FakeFingertip(rate_hz=200.0) as fake:
        cfg = tactile_cfg(fake.port, str(mc.save(tmp_path / "c.npz", mc.linear(0.01))))
        status = await magtouch.probe(cfg, clock, 4.0)
    assert status.connected and status.rate_hz > 20 and fake.port in status.where
    cfg = tactile_cfg(str(tmp_path / "ttyACM9"), None)
    missing = await magtouch.probe(cfg, clock, 1.0)
    assert not missing.connected and "no such port" in missing.hint


# ---------------------------------------------------------------------------
# The calibration file
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npz", ".json"])
def test_calibration_round_trip(tmp_path: Path, suffix: str) -> None:
    d = poly_calibration(11)
    path = write_cal(tmp_path, d, "c" + suffix)
    cal = mc.load(path)
    x = np.random.default_rng(0).normal(0, 50, 12)
    z = (x - np.array(d["input_offset"])) / np.array(d["input_scale"])
    phi = np.array([math.prod(z[i] ** e[i] for i in range(12)) for e in d["exponents"]])
    np.testing.assert_allclose(cal.predict(x), np.array(d["coef"]) @ phi + np.array(d["intercept"]), rtol=1e-12)
    np.testing.assert_allclose(cal.predict(np.stack([x, x])), np.stack([cal.predict(x)] * 2))


def test_calibration_from_sklearn_attributes() -> None:
    class Poly:
        powers_ = np.vstack([np.zeros(12, int), np.eye(12, dtype=int)])

    class Ridge:
        coef_ = np.hstack([np.zeros((12, 1)), 0.5 * np.eye(12)])
        intercept_ = np.full(12, -1.0)

    cal = mc.from_sklearn(Poly(), Ridge())
    np.testing.assert_allclose(cal.predict(np.arange(12.0)), 0.5 * np.arange(12.0) - 1.0)


def test_calibration_file_errors(tmp_path: Path) -> None:
    good = mc.linear(0.01).to_dict()
    cases = {
        "format": {**good, "format": "something-else"},
        "version": {**good, "version": 2},
        "shape": {**good, "coef": [[1.0] * 5] * 12},
        "NaN": {**good, "intercept": [float("nan")] + [0.0] * 11},
        "whole": {**good, "exponents": [[0.5] * 12]},
        "missing": {k: v for k, v in good.items() if k != "coef"},
    }
    for name, d in cases.items():
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(d))
        with pytest.raises(mc.CalibrationError):
            mc.load(p)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(mc.CalibrationError, match="not a JSON"):
        mc.load(tmp_path / "bad.json")
    np.savez(tmp_path / "obj.npz", format=np.array(mc.FORMAT), version=np.array(1),
             exponents=np.array([None], dtype=object), coef=np.zeros(1), intercept=np.zeros(1))
    with pytest.raises(mc.CalibrationError, match="pickled"):
        mc.load(tmp_path / "obj.npz")
    with pytest.raises(mc.CalibrationError, match=".npz or .json"):
        mc.load(Path(mc.save(tmp_path / "ok.npz", mc.linear(1.0))).rename(tmp_path / "ok.pkl"))


def test_config_defaults_and_checks() -> None:
    c = MagTouchConfig()
    assert c.baseline_samples == 100 and c.taxel_order == [3, 2, 0, 1]
    assert (c.lsb_xy_ut, c.lsb_z_ut) == (0.150, 0.242)
    with pytest.raises(ValueError):
        MagTouchConfig(taxel_order=[0, 0, 1, 2])
