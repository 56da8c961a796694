"""Wire-level fakes of the rig's devices, for the drivers' tests (and anyone else's).

Each fake speaks its device's real protocol on a real transport -- a
pseudo-terminal pair for serial devices, a socket, or a bleak backend for BLE
-- so the driver under test runs unchanged.  Import them as ``fakes.<module>``
(pytest puts ``tests/`` on the path).  Among them:

* :mod:`fakes.pty` -- a pseudo-terminal pair: the driver opens the slave's path
  as if it were /dev/ttyUSB0, the fake reads and writes the master;
* :mod:`fakes.fake_kern` -- a Kern PCB scale speaking its RS-232 line protocol;
* :mod:`fakes.fake_magtouch` -- the MagTouch fingertip's Arduino streaming 0xAA frames;
* :mod:`fakes.fake_ble` -- the instrumented bottle as a BLE peripheral, with
  bleak client and scanner backends that reach it.

:mod:`fakes.act` is not a device: it holds the ACT tests' tiny configs and
data helpers (their session fixtures ``act_data`` and ``act_ckpt`` are in
tests/conftest.py).

The fakes take their values from callbacks, so a test can feed them the
simulated world's state and run the whole protocol against a real driver
(tests/test_mixed_rig.py).

The device fakes now live in the product, :mod:`squeezelab.sim.fakelab` (the fake lab,
``squeezelab sim fake-lab``, serves them to all seven real drivers at once,
tests/test_fake_lab.py); ``fakes.fake_kern`` and the others here are those very modules
under their old names.
"""
