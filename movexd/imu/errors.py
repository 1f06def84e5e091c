"""Errors of the IMU driver. Every message names the port and what went wrong."""

from __future__ import annotations


class ImuError(RuntimeError):
    """Base class: the IMU could not be configured or read."""


class ImuTimeoutError(ImuError):
    """The device did not answer a command within the timeout and retries."""


class ImuNackError(ImuError):
    """The device answered a command with NACK."""

    def __init__(self, message: str, command: str, code: int) -> None:
        super().__init__(message)
        self.command = command
        self.code = code


class ImuConfigError(ImuError, ValueError):
    """The requested configuration cannot work (rate, fields, bandwidth, baud)."""
