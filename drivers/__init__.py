"""Real hardware drivers, each behind the device interface of its kind (squeezelab.devices)."""
