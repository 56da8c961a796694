"""The fake lab: one simulated world, stepped in real time, behind seven wire-level fakes.

:class:`LabWorld` is the simulator's :class:`~squeezelab.sim.physics.BottleWorld` advanced to
the wall clock by a thread (200 Hz).  Its inputs are read from the fakes the real drivers
command -- never from the drivers:

* the opening is the fake Schunk's jaws (``max_pos - actual_pos``, where its simulated jaws
  are, moving toward the ``set_pos`` the driver wrote at the ``set_vel`` it wrote);
* the bottle's orientation is the fake UR3's wrist: the lab's ``inverted`` and ``upright``
  poses are joint poses (moveJ) that differ in the last joint by pi, and the orientation is
  how far that joint has turned (0 upright .. 1 inverted), so a turn takes as long as the fake
  arm's moveJ does;
* the trigger is the operator model (:class:`~squeezelab.sim.operator.OperatorModel`) watching
  the world's stream, as on the simulated rig -- or, during ``calibrate-trigger``, the simulated
  person at the terminal who releases and squeezes it when asked.

Its outputs are what the fakes send, through the device models of ``[sim.devices]`` where
the fake is the sensor: the bottle notifies the pressure at the opening with the MS5803's
noise and 0.1 mbar steps; the scale shows the pan (with the falling stream's impact) in
0.1 g; the fingertip's field is the contact force through a linear calibration; the camera's
frames are the simulator's renderer at the camera's native mode; the servo's Present
Position is the trigger's angle.

:class:`FakeLab` starts them, installs the two in-process seams (bleak's backend classes for
``squeezelab.drivers.ble_bottle``, the software camera for ``squeezelab.drivers.realsense``),
writes the rig config (``fakelab.toml``) and a linear fingertip calibration, and answers the
refill prompt of the real rig's :class:`~squeezelab.assistant.ConsoleAssistant` (the simulated
technician refills the world's bottle).
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from squeezelab.config import Config, load_config
from squeezelab.sim import fakelab as _pkg
from squeezelab.sim.operator import OperatorModel
from squeezelab.sim.physics import BottleWorld
from squeezelab.sim.randoms import Randoms
from squeezelab.sim.render import Snapshot, WristCameraRenderer

#: The lab trigger's own angles (degrees): what ``calibrate-trigger`` should measure.  The config
#: the lab writes starts from the Gello driver's placeholders (20, -22), as a new rig does.
TRIGGER_OPEN_DEG = 18.6
TRIGGER_CLOSED_DEG = -24.3
#: The arm's joints upright (the fake UR3's start) and inverted (the last joint turned by pi).
UPRIGHT_Q = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]
INVERTED_Q = [0.0, -1.57, 1.57, -1.57, -1.57, math.pi]
POSES = {
    "holder": [0.30, -0.20, 0.25, 0.0, 3.1416, 0.0],
    "grasp": [0.30, -0.20, 0.12, 0.0, 3.1416, 0.0],
    "above_scale": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
    "inverted": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
    "upright": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
}
CAMERA_SERIAL = "FAKELAB0435"
CAMERA_MODE = (424, 240, 30)           # a native D435 colour mode (width, height, fps); 16:9, cropped to 4:3
BOTTLE_ADDRESS = "FA:CE:1A:B0:00:01"
GRIPPER_SLAVE = 12
GRIPPER_MAX_POS = 82.9                 # mm: the fake EGK 40's stroke (the driver measures it at connect)
FINGERTIP_GAIN = 0.01                  # N per uT: the fingertip's linear calibration
#: The fingertip's untouched field (counts, PCB order X0 Y0 Z0 X1 ...): what the driver's baseline removes.
FINGERTIP_ZERO = np.array([1500, -20, 6000, 300, 2, 5400, 0, 800, 4000, 12, 7000, -3], np.int64)
WORLD_HZ = 200.0


class LabWorld:
    """The bottle world on the wall clock; fakes read it through the methods below (any thread)."""

    def __init__(self, cfg: Config, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed
        self.world = BottleWorld(cfg.sim, Randoms(self.rng("world")), t0=0.0)
        self.lock = threading.RLock()
        self._t0 = time.monotonic()
        self.jaws: Any = None           # () -> opening in mm (the fake gripper), or None
        self.wrist: Any = None          # () -> 0 upright .. 1 inverted (the fake arm), or None
        self.servo: Any = None          # the fake Dynamixel servo the trigger's angle goes to
        self.operator = OperatorModel.for_world(cfg.sim.operator, self.world, self.rng("operator"))
        #: None: the operator model holds the trigger; else this squeeze 0..1 (the person calibrating)
        self.trigger_hand: float | None = None
        self.trigger_value = 0.0
        #: every Present Position count the servo has shown (the test compares the trial's trigger with them)
        self.trigger_counts: set[int] = set()
        self._noise = self.rng("sensors")
        self._last_pan = (0.0, 0.0)
        self._pan_rate = 0.0
        self.steps = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        b = cfg.sim.bottle
        w, h, _ = CAMERA_MODE
        c = cfg.sim.devices.camera
        self.renderer = WristCameraRenderer(h, w, b.diameter_mm, self.rng("camera"), c.noise, c.brightness_jitter,
                                            b.orifice.diameter_mm)

    def rng(self, name: str) -> np.random.Generator:
        key = sum(ord(c) * 131**i for i, c in enumerate(name)) % (2**32)
        return np.random.default_rng(np.random.SeedSequence([self.seed, key]))

    def now(self) -> float:
        return time.monotonic() - self._t0

    # -- the world's thread ------------------------------------------------------------

    def start(self) -> "LabWorld":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fakelab-world", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _run(self) -> None:
        period = 1.0 / WORLD_HZ
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.step()
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -0.1:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def step(self) -> None:
        t = self.now()
        with self.lock:
            w = self.world
            if self.jaws is not None:
                width = self.jaws()
                if width is not None:
                    w.external_width = width
            if self.wrist is not None:
                s = self.wrist()
                if s is not None:
                    w.orient = min(1.0, max(0.0, s))
            w.advance_to(t)
            pan = w.pan_g + w.impact_g
            t_last, pan_last = self._last_pan
            if t > t_last + 0.1:
                self._pan_rate = (pan - pan_last) / (t - t_last)
                self._last_pan = (t, pan)
            g = self.operator(t) if self.trigger_hand is None else self.trigger_hand
            self.trigger_value = g
            self.steps += 1
        if self.servo is not None:
            deg = TRIGGER_OPEN_DEG + g * (TRIGGER_CLOSED_DEG - TRIGGER_OPEN_DEG)
            self.servo.set_degrees(deg)
            self.trigger_counts.add(self.servo.position)

    # -- what the fakes send --------------------------------------------------------------

    def pressure_payload(self) -> tuple[float, float]:
        """The MS5803 reading: (mbar, degC), with the sensor's noise and 0.1 mbar steps."""
        c = self.cfg.sim.devices.pressure
        with self.lock:
            p = self.world.sensor_pa
        p += c.offset_pa + c.noise_pa * self._noise.normal()
        if c.quantum_pa > 0:
            p = round(p / c.quantum_pa) * c.quantum_pa
        return p / 100.0, 22.0

    def scale_grams(self) -> float:
        """The pan's gross weight with the falling stream's impact, and the scale's noise."""
        with self.lock:
            g = self.world.pan_g + self.world.impact_g
        return g + self.cfg.sim.devices.scale.noise_g * self._noise.normal()

    def scale_stable(self) -> bool:
        return abs(self._pan_rate) < self.cfg.sim.devices.scale.unstable_rate_g_s

    def fingertip_counts(self) -> np.ndarray:
        """The four taxels' fields (counts) for the contact force: normal and shear spread evenly."""
        with self.lock:
            normal, shear, _ = self.world.contact()
        noise = self.cfg.sim.devices.tactile.noise_n
        f = np.zeros((4, 3))
        f[:, 1] = shear / 4.0
        f[:, 2] = -normal / 4.0                           # compression is negative z
        f += noise * self._noise.standard_normal((4, 3))
        from squeezelab.sim.fakelab.magtouch import counts_for_field

        return FINGERTIP_ZERO + counts_for_field(f.reshape(12) / FINGERTIP_GAIN)

    def frame(self) -> np.ndarray:
        """The wrist camera's view now, at the camera's native mode."""
        with self.lock:
            w = self.world
            snap = Snapshot(
                t=w.t, width_mm=w.opening, squeeze_mm=w.squeeze_depth(), orient=w.orient,
                fill=w.liquid_ml / w.b.volume_ml, flow_g_s=w.stream_flow_g_s(),
                jet_speed=math.sqrt(max(0.0, 2 * (w.p_open - w.p_atm) / 1000.0)),
                pan_g=w.pan_g, held=w.held, bubble=w.t < w.bubble_until)
        return self.renderer.render(snap)

    def refill(self) -> None:
        with self.lock:
            self.world.fill()


class _LabBottle:
    """Factory of the lab's BLE bottle: :class:`~squeezelab.sim.fakelab.ble.FakeBottle` whose
    notifications run on the event loop of the central that subscribes (the driver's loop;
    each command's ``asyncio.run`` is a new one)."""

    @staticmethod
    def make(**kw: Any) -> Any:
        from squeezelab.sim.fakelab.ble import FakeBottle

        class LabBottle(FakeBottle):
            def subscribe(self, handle: int, callback: Any) -> None:
                super().subscribe(handle, callback)
                loop = asyncio.get_running_loop()
                if self._task is None or self._task.done() or self._task.get_loop() is not loop:
                    self._task = loop.create_task(self._notify_loop())

            def release(self, central: Any) -> None:
                super().release(central)
                if self._task is not None:
                    self._task.cancel()
                    self._task = None

        return LabBottle(**kw)


class FakeLab:
    """Every fake, one world; ``with FakeLab(out) as lab:`` then run commands with ``lab.config_path``."""

    def __init__(self, out: Path, *, cfg: Config | None = None, seed: int = 0, keep_frames: bool = False) -> None:
        self.out = Path(out)
        self.cfg = cfg if cfg is not None else load_config(None)
        self.seed = seed
        self.keep_frames = keep_frames
        self.world = LabWorld(self.cfg, seed)
        self.config_path = self.out / "fakelab.toml"
        self.calibration_path = self.out / "magtouch-linear.json"
        self.fakes: dict[str, Any] = {}
        self.refills = 0
        #: the camera's frames as sent (only with ``keep_frames``: the test's reference)
        self.frames_sent: list[np.ndarray] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: threading.Thread | None = None
        self._saved: dict[str, Any] = {}
        self.started = False
        #: the fakes stopped on purpose (:meth:`stop_fake`), in order
        self.stopped: list[str] = []

    # -- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> "FakeLab":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> "FakeLab":
        if _pkg.active_lab() is not None:
            raise RuntimeError("a fake lab is already running in this process")
        self.out.mkdir(parents=True, exist_ok=True)
        try:
            self._start_fakes()
            self.world.start()
            self._install_seams()
            self.write_config()
        except BaseException:
            self.stop()
            raise
        _pkg._set_active(self)
        self.started = True
        return self

    def _start_fakes(self) -> None:
        from squeezelab.sim.fakelab.ble import FakeAir
        from squeezelab.sim.fakelab.bks import FakeBKS
        from squeezelab.sim.fakelab.camera import FakeRealSense
        from squeezelab.sim.fakelab.dynamixel import FakeDynamixelBus
        from squeezelab.sim.fakelab.kern import FakeKernScale
        from squeezelab.sim.fakelab.magtouch import FakeFingertip
        from squeezelab.sim.fakelab.rtde import FakeURController

        w = self.world
        d = self.cfg.sim.devices
        # The gripper: a Modbus RTU server with its own event loop, in its own thread.
        self._loop = asyncio.new_event_loop()
        self._loop_thread = threading.Thread(target=self._loop.run_forever, name="fakelab-modbus", daemon=True)
        self._loop_thread.start()
        bks = FakeBKS(slave=GRIPPER_SLAVE, max_pos=GRIPPER_MAX_POS, start_pos=0.0)
        asyncio.run_coroutine_threadsafe(bks.start(), self._loop).result(10.0)
        self.fakes["gripper"] = bks
        w.jaws = lambda: GRIPPER_MAX_POS - bks.peek()
        # The arm: RTDE, dashboard and script ports on a random 127.x.y.z.
        ur = FakeURController()
        ur.q = list(UPRIGHT_Q)
        ur.tcp = list(POSES["holder"])
        ur.start()
        self.fakes["arm"] = ur

        def wrist() -> float:
            with ur.lock:
                ur._advance()
                return ur.q[5] / math.pi

        w.wrist = wrist
        # The trigger: a Dynamixel bus on a pty, the servo's angle set by the world's thread.
        bus = FakeDynamixelBus(7)
        bus.__enter__()
        w.servo = bus.servo(7)
        self.fakes["trigger"] = bus
        # The scale and the fingertip: ptys.
        rate = (d.scale.rate_min_hz + d.scale.rate_max_hz) / 2.0
        self.fakes["scale"] = FakeKernScale(rate_hz=rate, weight=w.scale_grams, stable=w.scale_stable).start()
        self.fakes["tactile"] = FakeFingertip(rate_hz=d.tactile.rate_hz, counts=w.fingertip_counts).start()
        # The bottle: a BLE peripheral in a fake radio environment (bleak's backend seam).
        air = FakeAir()
        bottle = air.add(_LabBottle.make(address=BOTTLE_ADDRESS, name="SqueezeBottle", rate_hz=d.pressure.rate_hz,
                                         source=w.pressure_payload))
        self.air = air
        self.fakes["pressure"] = bottle
        # The camera: a software device fed rendered frames.
        width, height, fps = CAMERA_MODE
        render = self._keep_frame if self.keep_frames else w.frame
        self.fakes["camera"] = FakeRealSense(serial=CAMERA_SERIAL, width=width, height=height, fps=fps,
                                             render=render).run()

    def _keep_frame(self) -> np.ndarray:
        img = self.world.frame()
        self.frames_sent.append(img)
        return img

    def _install_seams(self) -> None:
        from squeezelab.drivers import ble_bottle, realsense

        client, scanner = self.air.backends()
        self._saved["ble"] = ble_bottle.DEFAULT_BACKENDS
        ble_bottle.DEFAULT_BACKENDS = ble_bottle.BleakBackends(client, scanner)
        realsense.SOFTWARE_CAMERAS[CAMERA_SERIAL] = self.fakes["camera"]

    def stop(self) -> None:
        if _pkg.active_lab() is self:
            _pkg._set_active(None)
        if "ble" in self._saved:
            from squeezelab.drivers import ble_bottle, realsense

            ble_bottle.DEFAULT_BACKENDS = self._saved.pop("ble")
            realsense.SOFTWARE_CAMERAS.pop(CAMERA_SERIAL, None)
        self.world.stop()
        for kind in ("camera", "scale", "tactile", "trigger", "arm", "gripper", "pressure"):
            self.stop_fake(kind)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            if self._loop_thread is not None:
                self._loop_thread.join(5.0)
            self._loop.close()
            self._loop = None
        self.started = False

    def stop_fake(self, kind: str) -> None:
        """Stop one fake (its device goes away as if unplugged); the others keep running."""
        fake = self.fakes.pop(kind, None)
        if fake is None:
            return
        self.stopped.append(kind)
        if kind == "gripper":
            if self._loop is not None and self._loop.is_running():
                asyncio.run_coroutine_threadsafe(fake.stop(), self._loop).result(5.0)
            self.world.jaws = None
        elif kind == "arm":
            fake.close()
            self.world.wrist = None
        elif kind == "trigger":
            self.world.servo = None
            fake.close()
        elif kind == "pressure":
            fake.paused = True
            fake.advertising = False
            if fake in self.air.peripherals:
                self.air.peripherals.remove(fake)
        elif kind == "camera":
            fake.close()
        elif kind == "scale":                   # unplugged: the pty and the port's path go away
            fake.__exit__(None, None, None)
        else:                                   # tactile: the pty goes away
            fake.stop()
        self.fakes[f"stopped:{kind}"] = fake

    # -- the rig config -------------------------------------------------------------------------

    def write_config(self) -> Path:
        from squeezelab.drivers import magtouch_calibration as mc
        from squeezelab.outputs import atomic_write_text

        mc.save(self.calibration_path, mc.linear(FINGERTIP_GAIN))
        # The trigger's calibration belongs to the (lab's) trigger, not to one session: a config
        # written before, once `calibrate-trigger` measured the angles, keeps them.
        open_deg, closed_deg = 20.0, -22.0
        if self.config_path.is_file():
            try:
                old = load_config(self.config_path).rig.trigger
                open_deg, closed_deg = float(old.open_deg), float(old.closed_deg)
            except Exception:  # noqa: BLE001 - an unreadable old file is simply rewritten
                pass
        width, height, fps = CAMERA_MODE
        cam = self.cfg.rig.camera
        pol_h, pol_w = (getattr(cam, "height", 72), getattr(cam, "width", 96))
        ur = self.fakes["arm"]
        preset = self.cfg.sim.bottle.preset if getattr(self.cfg.sim.bottle, "preset", None) else "condiment-xanthan"

        def arr(v: list[float]) -> str:
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"

        text = f"""# The fake lab's rig: the paper's real drivers, each pointed at its wire-level fake.
# Written by `squeezelab sim fake-lab` (seed {self.seed}); valid while that command runs --
# the ports, the address and the host below exist only inside it.  Every device here is a real
# driver (the clock is real time); the world behind the fakes is the simulator's.

seed = {self.seed}

[rig]
name = "fakelab"
clock = "realtime"
refill = "prompt"          # the lab's simulated technician answers the prompt

[rig.pressure]
driver = "ble"
address = "{BOTTLE_ADDRESS}"      # a fake BLE peripheral behind bleak's backend seam
payload_format = "<ff"
pressure_scale = 100.0
scan_timeout_s = 3.0

[rig.scale]
driver = "kern"
port = "{self.fakes['scale'].port}"
baud = 9600
mode = "continuous"

[rig.tactile]
driver = "magtouch"
port = "{self.fakes['tactile'].port}"
baud = 115200
calibration = "{self.calibration_path}"
baseline_samples = 30

[rig.camera]
driver = "realsense"
serial = "{CAMERA_SERIAL}"             # a pyrealsense2 software device in this process
capture_width = {width}
capture_height = {height}
fps = {fps}
format = "rgb8"
height = {pol_h}
width = {pol_w}

[rig.gripper]
driver = "schunk"
port = "{self.fakes['gripper'].url}"   # a Modbus RTU server behind a TCP "cable"
baud = 115200
parity = "E"
slave = {GRIPPER_SLAVE}

[rig.arm]
driver = "ur3"
host = "{ur.host}"          # the fake UR controller (RTDE 30004, script 30003, dashboard 29999)
speed = 0.25
joint_speed = 1.05

[rig.arm.poses]
""" + "".join(f"{k} = {arr(v)}\n" for k, v in POSES.items()) + f"""
[rig.arm.joint_poses]       # the turn: the last joint by pi (moveJ)
inverted = {arr(INVERTED_Q)}
upright = {arr(UPRIGHT_Q)}

[rig.trigger]
driver = "gello"
port = "{self.fakes['trigger'].port}"
baud = 57600
servo_id = 7
open_deg = {open_deg!r}             # `squeezelab calibrate-trigger` measures the lab's trigger (first: the
closed_deg = {closed_deg!r}          # driver's placeholders, 20 and -22, as a new rig)

[rig.hand]
driver = "sim"              # the lab has no person squeezing by hand (manual trials stay simulated)

[sim.bottle]
preset = "{preset}"
"""
        atomic_write_text(self.config_path, text)      # whole or not at all (a full disk: one line)
        load_config(self.config_path)          # what it wrote must be a valid config
        return self.config_path

    # -- the people of the lab ---------------------------------------------------------------------

    def answer_refill(self, prompt: str) -> str:
        """The refill prompt of the real rig, answered: the technician refills the bottle."""
        self.world.refill()
        self.refills += 1
        return ""

    def person_at_terminal(self) -> "TriggerCalibrator":
        return TriggerCalibrator(self.world)

    def summary(self) -> dict[str, Any]:
        """What each fake did (for the benchmark and the command's last line)."""
        f = {k: v for k, v in self.fakes.items()}
        out: dict[str, Any] = {"world_steps": self.world.steps, "refills": self.refills}
        if "pressure" in f:
            out["ble_notifications"] = len(f["pressure"].sent)
        if "scale" in f:
            out["kern_lines"] = len(f["scale"].sent)
        if "tactile" in f:
            out["magtouch_frames"] = len(f["tactile"].sent)
        if "gripper" in f:
            out["modbus_requests"] = f["gripper"].requests
            out["gripper_moves"] = len(f["gripper"].moves)
        if "arm" in f:
            out["arm_commands"] = len(f["arm"].commands)
        if "camera" in f:
            out["camera_frames"] = f["camera"].sent
        if "trigger" in f:
            out["dynamixel_reads"] = f["trigger"].reads
        return out


class TriggerCalibrator:
    """The person at the terminal during ``calibrate-trigger``: stands in for ``sys.stdin``.

    Each line the command reads is an answer to its prompt -- the first releases the trigger,
    the second squeezes it fully (the lab trigger's true angles, :data:`TRIGGER_OPEN_DEG`,
    :data:`TRIGGER_CLOSED_DEG`) -- and then Enter."""

    def __init__(self, world: LabWorld) -> None:
        self.world = world
        self.answers = 0

    def readline(self) -> str:
        self.answers += 1
        if self.answers > 2:
            return ""
        self.world.trigger_hand = 0.0 if self.answers == 1 else 1.0
        self.world.step()
        time.sleep(0.05)                         # the servo has moved before Enter is pressed
        return "\n"

    def isatty(self) -> bool:
        return False

    def __enter__(self) -> "TriggerCalibrator":
        self._stdin = sys.stdin
        sys.stdin = self  # type: ignore[assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        sys.stdin = self._stdin
        self.world.trigger_hand = None

