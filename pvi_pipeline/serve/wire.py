"""The wire format of `pvi-pipeline serve`: msgpack maps in binary websocket frames.

Every message is one msgpack map with a "type" key. numpy arrays travel as openpi's
`msgpack_numpy` encodes them, a map

    {"__ndarray__": True, "data": <raw bytes, C order>, "dtype": "<f4", "shape": [14]}

(`dtype` is numpy's `dtype.str`, so the byte order is explicit; no object, void or complex
arrays), and numpy scalars as {"__npgeneric__": True, "data": <python value>, "dtype": "<f8"}.
Any msgpack library can read and write these without numpy-specific extensions.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from pvi_pipeline.errors import UserError

PROTOCOL_VERSION = 1
# Largest accepted message: three 480x640 RGB frames are 2.8 MB, paper-size 384 px crops far less.
MAX_MESSAGE_BYTES = 64 * 2**20
_REFUSED_KINDS = {"O": "object", "V": "void", "c": "complex"}


class WireError(UserError):
    """A frame that is not a valid message of this protocol (the field named in the message)."""


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(
                f"cannot send a numpy array of {_REFUSED_KINDS[obj.dtype.kind]} dtype {obj.dtype}"
            )
        return {
            "__ndarray__": True,
            "data": np.ascontiguousarray(obj).tobytes(),
            "dtype": obj.dtype.str,
            "shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {"__npgeneric__": True, "data": obj.item(), "dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__} (only msgpack types and numpy arrays)")


def _decode(obj: dict):
    if obj.get("__ndarray__") is True:
        return _decode_array(obj)
    if obj.get("__npgeneric__") is True:
        return _dtype(obj.get("dtype")).type(obj.get("data"))
    return obj


def _dtype(text) -> np.dtype:
    try:
        dtype = np.dtype(str(text))
    except TypeError:
        raise WireError(f"array dtype {text!r} is not a numpy dtype string such as '<f4' or '|u1'") from None
    if dtype.kind in _REFUSED_KINDS:
        raise WireError(f"array dtype {text!r}: {_REFUSED_KINDS[dtype.kind]} arrays are not accepted")
    return dtype


def _decode_array(obj: dict) -> np.ndarray:
    dtype, shape, data = _dtype(obj.get("dtype")), obj.get("shape"), obj.get("data")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise WireError(f"array shape {shape!r}: expected a list of non-negative integers")
    if not isinstance(data, bytes):
        raise WireError(f"array data: expected msgpack bin bytes, got {type(data).__name__}")
    need = math.prod(shape) * dtype.itemsize
    if len(data) != need:
        raise WireError(f"array of dtype {dtype.str} and shape {shape} needs {need} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)  # read-only view of the frame's bytes


def pack(message: dict) -> bytes:
    """One message as the bytes of a binary websocket frame."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(frame) -> dict:
    """The message of a received frame; WireError for text frames, bad msgpack, no "type" key."""
    if isinstance(frame, str):
        raise WireError("text frame: send binary frames holding one msgpack map each")
    try:
        message = msgpack.unpackb(frame, object_hook=_decode, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several types (ExtraData, FormatError, ValueError...)
        detail = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        raise WireError(f"undecodable msgpack frame ({detail})") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise WireError('a message must be a msgpack map with a string "type" key')
    return message
