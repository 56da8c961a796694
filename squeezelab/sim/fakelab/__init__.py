"""The fake lab: every device's wire-level fake, fed by one simulated world, for the real drivers.

``squeezelab sim fake-lab --out DIR [COMMAND ...]`` (:mod:`squeezelab.cli.fakelab`) starts
:class:`~squeezelab.sim.fakelab.lab.FakeLab` and runs a squeezelab command beside it, in the
same process, with the rig config it wrote (``DIR/fakelab.toml``): the **real** drivers, each
pointed at its fake --

* the bottle (``ble``): a BLE peripheral behind bleak's ``backend=`` seam (:mod:`.ble`);
* the Kern scale (``kern``) and the fingertip (``magtouch``): pseudo-terminals (:mod:`.kern`,
  :mod:`.magtouch`);
* the Schunk EGK (``schunk``): a Modbus RTU server behind a ``socket://`` cable (:mod:`.bks`);
* the UR3 (``ur3``): a fake RTDE / dashboard / script controller on a random 127.x.y.z (:mod:`.rtde`);
* the RealSense (``realsense``): a ``pyrealsense2.software_device`` fed live rendered frames (:mod:`.camera`);
* the Gello trigger (``gello``): a Dynamixel 2.0 servo on a pseudo-terminal (:mod:`.dynamixel`).

The fakes were the driver tests' (``tests/fakes/`` keeps their old names as aliases); the
world that feeds them (:mod:`.lab`) is the simulator's :class:`~squeezelab.sim.physics.BottleWorld`
stepped in real time, its inputs read from the fakes (the jaws of the fake gripper, the joints
of the fake arm) and its outputs sent by them.

Why in one process: two of the seven fakes can only be reached from inside the process that
runs the driver -- bleak's backend is a class handed to the driver, and a librealsense software
device lives in the process that created it.  So the lab runs the command, not the other way
round; everything else goes over its real transport (ptys, TCP, Modbus RTU frames, RTDE).

This module is light (no SDK): :func:`active_lab` is what the rig asks (who answers a refill
prompt) while a lab runs.
"""

from __future__ import annotations

from typing import Any

_ACTIVE: Any = None


def active_lab() -> Any:
    """The running :class:`~squeezelab.sim.fakelab.lab.FakeLab` of this process, or None."""
    return _ACTIVE


def _set_active(lab: Any) -> None:
    global _ACTIVE
    _ACTIVE = lab
