"""Moved to :mod:`squeezelab.sim.fakelab.magtouch` (the fake lab serves it to the real drivers outside
the tests too); this name stays for the tests and is the very same module object."""

import sys

from squeezelab.sim.fakelab import magtouch as _moved

sys.modules[__name__] = _moved
