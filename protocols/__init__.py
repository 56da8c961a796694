"""Protocols: the data-collection procedures, each an explicit state machine."""
