"""Shipped data: rig configs and bottle presets."""
