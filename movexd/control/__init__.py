"""The control API: a Unix-socket msgpack server the daemon runs, and its client."""

from movexd.control.client import ControlClient, ControlError, Unreachable, default_socket
from movexd.control.protocol import Refused
from movexd.control.schema import MODES, SchemaError, validate_args, validate_request
from movexd.control.server import ControlServer

__all__ = ["ControlClient", "ControlError", "ControlServer", "MODES", "Refused", "SchemaError",
           "Unreachable", "default_socket", "validate_args", "validate_request"]
