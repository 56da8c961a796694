"""Moved to :mod:`squeezelab.sim.fakelab.pty` (the fake lab serves it to the real drivers outside
the tests too); this name stays for the tests and is the very same module object."""

import sys

from squeezelab.sim.fakelab import pty as _moved

sys.modules[__name__] = _moved
