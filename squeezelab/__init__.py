"""squeezelab: a lab controller for learning to squeeze a constant flow from an instrumented bottle."""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("squeezelab")
except _metadata.PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.1.0+src"

SCHEMA_VERSION = 1
