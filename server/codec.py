"""The PANGU network protocol as a pure codec: bytes <-> requests and replies, no sockets.

Sources (public, read to learn the wire format; no code copied)
---------------------------------------------------------------
* ``pan_protocol_lib.h`` (University of Dundee, client library of PANGU 1.20 protocol):
  every client message number below (0-35, 256-299) and every server reply number (0-17).
* ``pan_protocol_lib.cpp``: the request and reply layouts of the messages we implement
  (field order and types; "IMPLEMENTS Name (number)" comments tie each to its number).
* ``pan_socket_io.cpp``: the primitive encodings (below).
* The handshake: the client sends its protocol version as one ulong (``0x114`` = 1.20 for
  that library) and waits for an Okay reply.
* PANGU.jl (Julia) drives PANGU through its Java client library; it was read for how
  clients call the messages (camera ids from 0, Sun distance in metres, raw grey images),
  not for the wire format.

Every message number here is from the header (none guessed). Request layouts not spelled out
by the public library (or not read: 20-22, 35, 263, 264, 266, 272, 293-299) are not decoded:
such a request gets the Error reply without its body being consumed. The Java client's later
camera/detector setters (focal length, detector gain, exposure, ...) have no numbers in the
1.20 library and are therefore not served.

Primitive encodings (all confirmed in ``pan_socket_io.cpp``)
-----------------------------------------------------------
``ulong``/``long``  32-bit, big-endian (network order).
``bool``            one byte, 0 or 1.
``float``           not IEEE order: the 32-bit word ``((fraction << 1 | sign) << 8) | exponent``
                    (23-bit fraction, 8-bit biased exponent of the IEEE single), sent as a
                    big-endian ulong.
``double``          the 64-bit word ``((fraction << 1 | sign) << 11) | exponent`` (52-bit
                    fraction, 11-bit exponent), sent as its low 32-bit word first, then the
                    high word, each big-endian.
``string``          ushort length (including the NUL, padded to even), bytes, NUL, pad.

Errors
------
A request the codec cannot accept raises :class:`ProtocolError` carrying our error code
(:class:`ErrorCode`; PANGU's own numeric error codes are not in the public library, so these
are lunarsim's) and how the stream stands: ``in_sync`` (the whole request was consumed, the
connection stays usable) and ``drain`` (payload bytes still to discard to get back in sync,
or None when that is impossible or too large: the server then closes the connection).
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Protocol versions we accept in the handshake: any 1.x (``0x100 + minor``). We know 1.20
#: (``VERSION_KNOWN``); messages added by later 1.x versions get the Error reply.
VERSION_MIN = 0x100
VERSION_KNOWN = 0x114
VERSION_MAX = 0x1FF

#: Largest element count of an array request (elevations, points) or DEM [elements].
MAX_ELEMENTS = 1 << 20
#: Largest Echo payload [bytes].
MAX_ECHO_BYTES = 1 << 24
#: Largest declared payload the server discards to stay in sync after refusing it [bytes].
MAX_DRAIN_BYTES = 1 << 26


class Msg(IntEnum):
    """Client message numbers (``pan_protocol_lib.h``, protocol 1.20)."""

    GOODBYE = 0
    GET_IMAGE = 1
    GET_ELEVATION = 2
    GET_ELEVATIONS = 3
    LOOKUP_POINT = 4
    LOOKUP_POINTS = 5
    GET_POINT = 6
    GET_POINTS = 7
    ECHO = 8
    GET_RANGE_IMAGE = 9
    GET_RANGE_TEXTURE = 10
    GET_VIEWPOINT_BY_DEGREES_S = 11
    GET_VIEWPOINT_BY_QUATERNION_S = 12
    GET_LIDAR_PULSE_RESULT = 13
    GET_LIDAR_MEASUREMENT = 14
    GET_RADAR_RESPONSE = 15
    GET_VIEWPOINT_BY_DEGREES_D = 16
    GET_VIEWPOINT_BY_QUATERNION_D = 17
    GET_JOINTS = 18
    GET_JOINT_CONFIG = 19
    GET_FRAMES = 20
    GET_FRAME = 21
    GET_FRAME_AS_RADIANS = 22
    GET_SURFACE_ELEVATION = 23
    GET_SURFACE_ELEVATIONS = 24
    GET_SURFACE_PATCH = 25
    GET_VIEWPOINT_BY_RADIANS = 26
    QUIT = 27
    GET_VIEWPOINT_BY_FRAME = 28
    GET_CAMERA_PROPERTIES = 29
    GET_VIEWPOINT_BY_CAMERA = 30
    GET_VIEW_AS_DEM = 31
    GET_LIDAR_MEASUREMENT_D = 32
    GET_TIME_TAG = 33
    GET_LIDAR_MEASUREMENT_S = 34
    GET_LIDAR_SNAPSHOT = 35
    SET_VIEWPOINT_BY_DEGREES_S = 256
    SET_VIEWPOINT_BY_QUATERNION_S = 257
    SET_AMBIENT_LIGHT = 258
    SET_SUN_COLOUR = 259
    SET_SKY_TYPE = 260
    SET_FIELD_OF_VIEW_BY_DEGREES = 261
    SET_ASPECT_RATIO = 262
    SET_BOULDER_VIEW = 263
    SET_SURFACE_VIEW = 264
    SET_LIDAR_PARAMETERS = 265
    SET_CORNER_CUBES_S = 266
    SET_CORNER_CUBE_ATTITUDE = 267
    SET_VIEWPOINT_BY_DEGREES_D = 268
    SET_VIEWPOINT_BY_QUATERNION_D = 269
    SET_OBJECT_POSITION_ATTITUDE = 270
    SET_SUN_BY_DEGREES = 271
    SET_JOINT_CONFIG = 272
    SET_STAR_QUATERNION = 273
    SET_STAR_MAGNITUDES = 274
    SET_SECONDARY_BY_DEGREES = 275
    SET_GLOBAL_TIME = 276
    SET_OBJECT_VIEW = 277
    SET_VIEWPOINT_BY_RADIANS = 278
    SET_FIELD_OF_VIEW_BY_RADIANS = 279
    SET_SUN_BY_RADIANS = 280
    SET_SECONDARY_BY_RADIANS = 281
    SET_SKY_RGB = 282
    SET_SKY_CIE = 283
    SET_ATMOSPHERE_TAU = 284
    SET_GLOBAL_FOG_MODE = 285
    SET_GLOBAL_FOG_PROPERTIES = 286
    SET_ATMOSPHERE_MODE = 287
    SELECT_CAMERA = 288
    BIND_LIGHT_TO_CAMERA = 289
    CONFIGURE_LIGHT_BY_DEGREES = 290
    CONFIGURE_LIGHT_BY_RADIANS = 291
    SET_LIGHT_POSITION_DIRECTION = 292
    RENDER_TO_HOLD_BUFFER = 293
    DISPLAY_HOLD_BUFFER = 294
    SET_CORNER_CUBES_D = 295
    SET_PROJECTION_MODE = 296
    SET_ORTHO_FIELD_OF_VIEW = 297
    SET_LIDAR_SCAN = 298
    SET_CAMERA_MOTION = 299


class Reply(IntEnum):
    """Server reply numbers (``pan_protocol_lib.h``, protocol 1.20)."""

    OKAY = 0
    ERROR = 1
    IMAGE = 2
    FLOAT = 3
    FLOAT_ARRAY = 4
    POINT_3D = 5
    POINT_3D_ARRAY = 6
    MEMORY_BLOCK = 7
    ECHO_REPLY = 8
    LIDAR_PULSE_RESULT = 9
    LIDAR_MEASUREMENT = 10
    RADAR_RESPONSE = 11
    DOUBLE = 12
    DOUBLE_ARRAY = 13
    JOINT_LIST = 14
    FRAME_LIST = 15
    CAMERA_PROPERTIES = 16
    RAW_IMAGE = 17


class ErrorCode(IntEnum):
    """Codes of our Error replies (lunarsim's own: PANGU's are not public)."""

    UNKNOWN_MESSAGE = 1
    BAD_ARGUMENT = 2
    TOO_LARGE = 3
    UNSUPPORTED = 4
    INTERNAL = 5
    BAD_VERSION = 6


class ProtocolError(Exception):
    """A request the server answers with an Error reply (see the module docstring)."""

    def __init__(self, code: ErrorCode, message: str, *, in_sync: bool = True, drain: int | None = 0):
        super().__init__(message)
        self.code = ErrorCode(code)
        self.message = message
        self.in_sync = in_sync
        self.drain = drain


class Truncated(Exception):
    """The byte source ended inside a message (the peer closed the connection)."""


# --------------------------------------------------------------------------- primitives


def encode_floats(values: ArrayLike) -> bytes:
    """PANGU single-precision words of ``values`` (any shape, flattened), big-endian."""
    bits = np.ascontiguousarray(values, dtype=np.float32).reshape(-1).view(np.uint32).astype(np.uint32)
    sign, exponent, fraction = bits >> 31, (bits >> 23) & 0xFF, bits & 0x7FFFFF
    word = (((fraction << 1) | sign) << 8) | exponent
    return word.astype(">u4").tobytes()


def decode_floats(data: bytes) -> NDArray[np.float32]:
    """Inverse of :func:`encode_floats`: (len(data) / 4,) float32."""
    word = np.frombuffer(data, dtype=">u4").astype(np.uint32)
    exponent, sign, fraction = word & 0xFF, (word >> 8) & 1, (word >> 9) & 0x7FFFFF
    return ((sign << 31) | (exponent << 23) | fraction).astype(np.uint32).view(np.float32)


def encode_doubles(values: ArrayLike) -> bytes:
    """PANGU double words of ``values``: low 32-bit word first, each big-endian."""
    bits = np.ascontiguousarray(values, dtype=np.float64).reshape(-1).view(np.uint64).astype(np.uint64)
    sign, exponent = bits >> np.uint64(63), (bits >> np.uint64(52)) & np.uint64(0x7FF)
    fraction = bits & np.uint64((1 << 52) - 1)
    word = (((fraction << np.uint64(1)) | sign) << np.uint64(11)) | exponent
    lo, hi = word & np.uint64(0xFFFFFFFF), word >> np.uint64(32)
    return np.column_stack([lo, hi]).astype(">u4").tobytes()


def decode_doubles(data: bytes) -> NDArray[np.float64]:
    """Inverse of :func:`encode_doubles`: (len(data) / 8,) float64."""
    w = np.frombuffer(data, dtype=">u4").astype(np.uint64).reshape(-1, 2)
    word = (w[:, 1] << np.uint64(32)) | w[:, 0]
    exponent, sign = word & np.uint64(0x7FF), (word >> np.uint64(11)) & np.uint64(1)
    fraction = (word >> np.uint64(12)) & np.uint64((1 << 52) - 1)
    bits = (sign << np.uint64(63)) | (exponent << np.uint64(52)) | fraction
    return bits.astype(np.uint64).view(np.float64)


def ulong(v: int) -> bytes:
    return struct.pack(">I", int(v) & 0xFFFFFFFF)


def encode_string(text: str) -> bytes:
    """PANGU string: ushort length (NUL included, padded to even), bytes, NUL, pad."""
    raw = text.encode("utf-8", "replace")[:65000] + b"\0"
    if len(raw) % 2:
        raw += b"\0"
    return struct.pack(">H", len(raw)) + raw


def decode_string(read: Callable[[int], bytes]) -> str:
    (n,) = struct.unpack(">H", read(2))
    return read(n).split(b"\0", 1)[0].decode("utf-8", "replace")


# --------------------------------------------------------------------------- requests

#: Fixed-layout requests: message -> field types (u ulong, f float, d double, b bool).
FIXED_LAYOUT: dict[Msg, str] = {
    Msg.GOODBYE: "",
    Msg.GET_IMAGE: "",
    Msg.GET_ELEVATION: "",
    Msg.LOOKUP_POINT: "ff",
    Msg.GET_POINT: "fff",
    Msg.GET_RANGE_IMAGE: "ff",
    Msg.GET_RANGE_TEXTURE: "",
    Msg.GET_VIEWPOINT_BY_DEGREES_S: "ffffff",
    Msg.GET_VIEWPOINT_BY_QUATERNION_S: "fffffff",
    Msg.GET_LIDAR_PULSE_RESULT: "ffffff",
    Msg.GET_LIDAR_MEASUREMENT: "f" * 25,
    Msg.GET_RADAR_RESPONSE: "uuuu" + "f" * 15 + "u" * 13,
    Msg.GET_VIEWPOINT_BY_DEGREES_D: "dddddd",
    Msg.GET_VIEWPOINT_BY_QUATERNION_D: "ddddddd",
    Msg.GET_JOINTS: "u",
    Msg.GET_JOINT_CONFIG: "uu",
    Msg.GET_SURFACE_ELEVATION: "bff",
    Msg.GET_SURFACE_PATCH: "bffuuff",
    Msg.GET_VIEWPOINT_BY_RADIANS: "dddddd",
    Msg.QUIT: "",
    Msg.GET_VIEWPOINT_BY_FRAME: "uu",
    Msg.GET_CAMERA_PROPERTIES: "u",
    Msg.GET_VIEWPOINT_BY_CAMERA: "u",
    Msg.GET_VIEW_AS_DEM: "ubuufff",
    Msg.GET_TIME_TAG: "",
    Msg.GET_LIDAR_MEASUREMENT_S: "f" * 25,
    Msg.GET_LIDAR_MEASUREMENT_D: "d" * 25,
    Msg.SET_VIEWPOINT_BY_DEGREES_S: "ffffff",
    Msg.SET_VIEWPOINT_BY_QUATERNION_S: "fffffff",
    Msg.SET_AMBIENT_LIGHT: "fff",
    Msg.SET_SUN_COLOUR: "fff",
    Msg.SET_SKY_TYPE: "u",
    Msg.SET_FIELD_OF_VIEW_BY_DEGREES: "f",
    Msg.SET_ASPECT_RATIO: "f",
    Msg.SET_VIEWPOINT_BY_DEGREES_D: "dddddd",
    Msg.SET_VIEWPOINT_BY_QUATERNION_D: "ddddddd",
    Msg.SET_OBJECT_POSITION_ATTITUDE: "uddddddd",
    Msg.SET_SUN_BY_DEGREES: "ddd",
    Msg.SET_STAR_QUATERNION: "dddd",
    Msg.SET_STAR_MAGNITUDES: "d",
    Msg.SET_SECONDARY_BY_DEGREES: "ddd",
    Msg.SET_GLOBAL_TIME: "d",
    Msg.SET_OBJECT_VIEW: "uu",
    Msg.SET_VIEWPOINT_BY_RADIANS: "dddddd",
    Msg.SET_FIELD_OF_VIEW_BY_RADIANS: "f",
    Msg.SET_SUN_BY_RADIANS: "ddd",
    Msg.SET_SECONDARY_BY_RADIANS: "ddd",
    Msg.SET_SKY_RGB: "fff",
    Msg.SET_SKY_CIE: "fff",
    Msg.SET_ATMOSPHERE_TAU: "ffffff",
    Msg.SET_GLOBAL_FOG_MODE: "u",
    Msg.SET_GLOBAL_FOG_PROPERTIES: "dddd",
    Msg.SET_ATMOSPHERE_MODE: "uuu",
    Msg.SELECT_CAMERA: "u",
    Msg.BIND_LIGHT_TO_CAMERA: "uub",
    Msg.CONFIGURE_LIGHT_BY_DEGREES: "u" + "f" * 15,
    Msg.CONFIGURE_LIGHT_BY_RADIANS: "u" + "f" * 15,
    Msg.SET_LIGHT_POSITION_DIRECTION: "udddddd",
    Msg.SET_LIDAR_PARAMETERS: "ffuuffuuuu" + "f" * 10 + "u" * 12,
    Msg.SET_CORNER_CUBE_ATTITUDE: "f" * 13,
}

#: Array requests: message -> (leading fixed fields, per-element float count).
ARRAY_LAYOUT: dict[Msg, tuple[str, int]] = {
    Msg.GET_ELEVATIONS: ("", 3),
    Msg.LOOKUP_POINTS: ("", 2),
    Msg.GET_POINTS: ("", 3),
    Msg.GET_SURFACE_ELEVATIONS: ("b", 2),
}

_SIZES = {"u": 4, "f": 4, "d": 8, "b": 1}


@dataclass
class Request:
    """One decoded client message.

    ``args``: the fixed fields in order (ints for u/b, Python floats for f/d);
    ``array``: (n, k) float32 elements of array requests; ``data``: Echo payload.
    """

    msg: Msg
    args: tuple = ()
    array: NDArray[np.float32] | None = None
    data: bytes | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.msg.name


def _read_fields(read: Callable[[int], bytes], layout: str) -> tuple:
    if not layout:
        return ()
    raw = read(sum(_SIZES[c] for c in layout))
    out, i = [], 0
    for c in layout:
        n = _SIZES[c]
        chunk = raw[i : i + n]
        i += n
        if c == "u":
            out.append(struct.unpack(">I", chunk)[0])
        elif c == "b":
            out.append(int(chunk[0] != 0))
        elif c == "f":
            out.append(float(decode_floats(chunk)[0]))
        else:
            out.append(float(decode_doubles(chunk)[0]))
    return tuple(out)


def read_request(read: Callable[[int], bytes]) -> Request:
    """Decode one request from ``read(n)`` (returns exactly n bytes or raises Truncated).

    Raises ProtocolError for unknown messages and refused sizes (see the module docstring).
    """
    (number,) = struct.unpack(">I", read(4))
    try:
        msg = Msg(number)
    except ValueError:
        raise ProtocolError(ErrorCode.UNKNOWN_MESSAGE, f"unknown message number {number}",
                            in_sync=False, drain=0) from None  # fmt: skip
    if msg in FIXED_LAYOUT:
        return Request(msg, _read_fields(read, FIXED_LAYOUT[msg]))
    if msg in ARRAY_LAYOUT:
        lead, k = ARRAY_LAYOUT[msg]
        args = _read_fields(read, lead)
        (n,) = struct.unpack(">I", read(4))
        nbytes = 4 * k * n
        if n > MAX_ELEMENTS:
            raise ProtocolError(ErrorCode.TOO_LARGE, f"{msg.name}: n = {n} elements: at most {MAX_ELEMENTS}",
                                drain=nbytes if nbytes <= MAX_DRAIN_BYTES else None)  # fmt: skip
        arr = decode_floats(read(nbytes)).reshape(n, k) if n else np.zeros((0, k), np.float32)
        return Request(msg, args, array=arr)
    if msg is Msg.ECHO:
        (n,) = struct.unpack(">I", read(4))
        if n > MAX_ECHO_BYTES:
            raise ProtocolError(ErrorCode.TOO_LARGE, f"ECHO: {n} bytes: at most {MAX_ECHO_BYTES}",
                                drain=n if n <= MAX_DRAIN_BYTES else None)  # fmt: skip
        return Request(msg, (), data=read(n))
    # A known message whose layout we do not decode (its length is unknown to us).
    raise ProtocolError(ErrorCode.UNSUPPORTED, f"{msg.name} ({int(msg)}) is not supported by lunarsim",
                        in_sync=False, drain=0)  # fmt: skip


def bytes_reader(data: bytes) -> Callable[[int], bytes]:
    """``read(n)`` over a bytes object (raises Truncated at the end)."""
    buf = io.BytesIO(data)

    def read(n: int) -> bytes:
        b = buf.read(n)
        if len(b) < n:
            raise Truncated(f"wanted {n} bytes, got {len(b)}")
        return b

    return read


def decode_stream(data: bytes) -> list[Request | ProtocolError]:
    """Every request of a byte string (pure; for tests and fuzzing). Stops at truncation."""
    read = bytes_reader(data)
    out: list[Request | ProtocolError] = []
    while True:
        try:
            out.append(read_request(read))
        except ProtocolError as e:
            out.append(e)
            if e.drain is None:
                break
            if e.drain:
                try:
                    read(e.drain)
                except Truncated:
                    break
        except Truncated:
            break
    return out


def encode_request(msg: Msg, *args, array: ArrayLike | None = None, data: bytes | None = None) -> bytes:
    """Bytes of a request (the client side; the inverse of :func:`read_request`)."""
    msg = Msg(msg)
    if msg in FIXED_LAYOUT:
        return ulong(msg) + _encode_fields(FIXED_LAYOUT[msg], args)
    if msg in ARRAY_LAYOUT:
        lead, k = ARRAY_LAYOUT[msg]
        a = np.asarray(array, dtype=np.float32).reshape(-1, k)
        return ulong(msg) + _encode_fields(lead, args) + ulong(len(a)) + encode_floats(a)
    if msg is Msg.ECHO:
        return ulong(msg) + ulong(len(data or b"")) + (data or b"")
    raise ValueError(f"{msg.name}: no request layout known")


def _encode_fields(layout: str, args) -> bytes:
    if len(args) != len(layout):
        raise ValueError(f"expected {len(layout)} arguments ({layout!r}), got {len(args)}")
    out = []
    for c, v in zip(layout, args, strict=True):
        if c == "u":
            out.append(ulong(v))
        elif c == "b":
            out.append(b"\1" if v else b"\0")
        elif c == "f":
            out.append(encode_floats([v]))
        else:
            out.append(encode_doubles([v]))
    return b"".join(out)


# --------------------------------------------------------------------------- replies


def okay() -> bytes:
    return ulong(Reply.OKAY)


def error(code: int, message: str) -> bytes:
    return ulong(Reply.ERROR) + ulong(code) + encode_string(message)


def image(payload: bytes) -> bytes:
    return ulong(Reply.IMAGE) + ulong(len(payload)) + payload


def echo_reply(payload: bytes) -> bytes:
    return ulong(Reply.ECHO_REPLY) + ulong(len(payload)) + payload


def float_reply(value: float, valid: bool) -> bytes:
    return ulong(Reply.FLOAT) + encode_floats([value]) + (b"\1" if valid else b"\0")


def double_reply(value: float, valid: bool) -> bytes:
    return ulong(Reply.DOUBLE) + encode_doubles([value]) + (b"\1" if valid else b"\0")


def _records(values: NDArray, valid: NDArray) -> bytes:
    """Per element: k PANGU floats then one bool byte."""
    v = np.asarray(values, dtype=np.float32)
    v = v[:, None] if v.ndim == 1 else v
    n, k = v.shape
    words = np.frombuffer(encode_floats(np.nan_to_num(v, nan=0.0)), dtype=np.uint8).reshape(n, 4 * k)
    flags = np.asarray(valid, dtype=np.uint8).reshape(n, 1)
    return np.hstack([words, flags]).tobytes()


def float_array(values: ArrayLike, valid: ArrayLike) -> bytes:
    v = np.asarray(values, dtype=np.float32).reshape(-1)
    return ulong(Reply.FLOAT_ARRAY) + ulong(len(v)) + _records(v, valid)


def point_reply(point: ArrayLike, valid: bool) -> bytes:
    p = np.nan_to_num(np.asarray(point, dtype=np.float32).reshape(3), nan=0.0)
    return ulong(Reply.POINT_3D) + encode_floats(p) + (b"\1" if valid else b"\0")


def point_array(points: ArrayLike, valid: ArrayLike) -> bytes:
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return ulong(Reply.POINT_3D_ARRAY) + ulong(len(p)) + _records(p, valid)


def lidar_pulse_result(range_m: float, cos_incidence: float) -> bytes:
    return ulong(Reply.LIDAR_PULSE_RESULT) + encode_floats([range_m, cos_incidence])


def camera_properties(width: int, height: int, hfov_rad: float, vfov_rad: float,
                      position: ArrayLike, q_scalar_first: ArrayLike) -> bytes:
    """CameraProperties reply: byte count, then w, h (ulong) and 9 doubles."""
    body = ulong(width) + ulong(height) + encode_doubles(
        [hfov_rad, vfov_rad, *np.asarray(position, float).reshape(3), *np.asarray(q_scalar_first, float).reshape(4)]
    )
    return ulong(Reply.CAMERA_PROPERTIES) + ulong(len(body)) + body


def no_camera_properties() -> bytes:
    """CameraProperties reply for an unknown camera (zero-length body, per the library)."""
    return ulong(Reply.CAMERA_PROPERTIES) + ulong(0)
