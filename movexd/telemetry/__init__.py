"""Telemetry: every control tick recorded to rotating msgpack files, without stalling the tick."""
