"""Wire format of the control socket.

Each message, in both directions, is a 4-byte big-endian length followed by that many bytes of
one msgpack map. A length prefix (rather than a bare msgpack stream) lets the server refuse an
oversized request from its header, before reading or decoding any of it.

Request:  ``{"op": str, "args": {..}, "id": any}``   (``id`` is echoed back if present)
Response: ``{"ok": True, "result": {..}, "id": ..}`` or
          ``{"ok": False, "error": {"code": str, "message": str}, "id": ..}``

Error codes: ``bad_request`` (not decodable / not a map), ``unknown_op``, ``invalid_argument``,
``too_large``, ``permission_denied``, ``refused`` (the daemon declined: reason in message),
``busy`` (too many connections), ``timeout``, ``internal``.
"""

from __future__ import annotations

import struct
from typing import Any

import msgpack

__all__ = ["HEADER", "MAX_REQUEST_BYTES", "MAX_RESPONSE_BYTES", "Refused", "encode",
           "decode", "error_response", "ok_response"]

HEADER = struct.Struct(">I")
MAX_REQUEST_BYTES = 4096
MAX_RESPONSE_BYTES = 4 * 1024 * 1024


class Refused(Exception):
    """Raised by the daemon's handler to decline a valid request (``movexctl`` exits 3)."""

    def __init__(self, reason: str, code: str = "refused") -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code


def encode(obj: Any) -> bytes:
    body = msgpack.packb(obj, use_bin_type=True)
    return HEADER.pack(len(body)) + body


def decode(body: bytes) -> Any:
    # Bounded decoder: a small frame cannot declare a huge container and make us allocate it.
    return msgpack.unpackb(body, raw=False, strict_map_key=True,
                           max_str_len=len(body), max_bin_len=len(body),
                           max_array_len=len(body), max_map_len=len(body), max_ext_len=len(body))


def ok_response(result: Any, req_id: Any = None) -> dict[str, Any]:
    resp: dict[str, Any] = {"ok": True, "result": result}
    if req_id is not None:
        resp["id"] = req_id
    return resp


def error_response(code: str, message: str, req_id: Any = None) -> dict[str, Any]:
    resp: dict[str, Any] = {"ok": False, "error": {"code": code, "message": message}}
    if req_id is not None:
        resp["id"] = req_id
    return resp
