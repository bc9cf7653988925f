"""Byte-stable encoders and decoders of the open formats a dataset is made of.

Everything here is a pure function of the array it encodes: no timestamps, host names,
library versions or other variable metadata end up in a file, so the same array always
gives the same bytes (given the same zlib/OpenEXR builds, which the manifest records).

- images: 16-bit grayscale PNG written by a minimal encoder of our own (IHDR, one IDAT
  with the "Up" filter on every row, IEND; zlib level from the scenario), or TIFF through
  ``tifffile`` (zlib, no JSON metadata). Any PNG/TIFF reader opens them.
- float layers: single-part scanline OpenEXR (ZIP compression by default). A (H, W) layer
  is channel ``Y``; (H, W, 3) is ``R, G, B``; (H, W, 4) ``R, G, B, A``; other channel
  counts ``c0, c1, ...``. float32, float16 and uint32 keep their pixel type.
- tables: CSV (RFC 4180 via :mod:`csv`, ``\\n`` line ends, header row). Floats are written
  with ``repr`` (shortest string that reads back to the same float64, so round trips are
  exact; ``nan``, ``inf``, ``-inf``), integers in decimal, booleans ``true``/``false``.
  A 2-D column of k <= 4 components is expanded to ``name_x, name_y, name_z, name_w`` (the
  scalar-last quaternion order); wider ones to ``name_0 .. name_{k-1}``.
"""

from __future__ import annotations

import csv
import io
import os
import re
import struct
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from lunarsim.errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_FILTER_UP = 2
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
_SUFFIXES = ("x", "y", "z", "w")

# --------------------------------------------------------------------------- images


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png16(image: np.ndarray, *, level: int = 3) -> bytes:
    """Encode a (H, W) uint16 image as a 16-bit grayscale PNG (deterministic bytes).

    Parameters
    ----------
    image : (H, W) uint16
        Digital numbers; row 0 is the top row.
    level : int
        zlib compression level, 0..9.
    """
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint16:
        raise InputError(
            f"image = array of shape {image.shape} and dtype {image.dtype}: "
            "expected a (H, W) uint16 array for a 16-bit PNG"
        )
    h, w = image.shape
    be = np.ascontiguousarray(image, dtype=">u2").view(np.uint8).reshape(h, 2 * w)
    raw = np.empty((h, 2 * w + 1), np.uint8)
    raw[:, 0] = _PNG_FILTER_UP
    raw[0, 1:] = be[0]
    np.subtract(be[1:], be[:-1], out=raw[1:, 1:])  # uint8 wrap-around = PNG's mod 256
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)  # 16-bit, grayscale, no interlace
    idat = zlib.compress(raw.tobytes(), level)
    return PNG_SIGNATURE + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def encode_tiff(image: np.ndarray) -> bytes:
    """Encode an image as a zlib-compressed TIFF without variable metadata."""
    import tifffile

    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.dtype not in (np.uint8, np.uint16):
        raise InputError(
            f"image = array of shape {image.shape} and dtype {image.dtype}: "
            "expected (H, W) or (H, W, C) uint8/uint16 for TIFF"
        )
    buf = io.BytesIO()
    tifffile.imwrite(buf, image, compression="zlib", metadata=None, software="lunarsim")
    return buf.getvalue()


def encode_image(image: np.ndarray, fmt: str, *, level: int = 3) -> bytes:
    """Encode a frame image as ``png`` or ``tiff``."""
    if fmt == "png":
        return encode_png16(image, level=level)
    if fmt == "tiff":
        return encode_tiff(image)
    raise InputError(f"output.image_format = {fmt!r}: expected 'png' or 'tiff'")


def read_file(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of a file; a missing or unreadable one is an InputError naming it."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise InputError(f"{os.fspath(path)}: {what} is missing") from None
    except OSError as e:
        raise InputError(f"{os.fspath(path)}: cannot read {what} ({e.strerror or e})") from None


def _damaged(source: str, kind: str, e: BaseException) -> InputError:
    return InputError(f"{source}: cannot decode the {kind} ({type(e).__name__}: {e}): the file is "
                      "damaged, truncated or not what its name says; lunarsim verify checks a dataset")


def decode_image(data: bytes | str | os.PathLike, *, source: str | None = None) -> np.ndarray:
    """Decode a PNG or TIFF image (bytes or a path) into a numpy array.

    16-bit images come back as (H, W) uint16 in native byte order. A damaged file is an
    :class:`InputError` naming ``source`` (default: the path), never a decoder's own error.
    """
    if not isinstance(data, bytes | bytearray):
        source = source or os.fspath(data)
        data = read_file(data, "image file")
    source = source or "<image bytes>"
    if data[:8] == PNG_SIGNATURE:
        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as im:
                mode = im.mode
                arr = np.asarray(im)
        except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError, zlib.error...
            raise _damaged(source, "PNG image", e) from None
        if mode.startswith("I") and arr.dtype != np.uint16:
            arr = arr.astype(np.uint16)
        return np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("="))
    import tifffile

    try:
        return tifffile.imread(io.BytesIO(data))
    except Exception as e:
        raise _damaged(source, "PNG or TIFF image", e) from None


# --------------------------------------------------------------------------- EXR layers

_EXR_COMPRESSION = {
    "none": "NO_COMPRESSION",
    "zip": "ZIP_COMPRESSION",
    "zips": "ZIPS_COMPRESSION",
    "piz": "PIZ_COMPRESSION",
    "rle": "RLE_COMPRESSION",
}
EXR_COMPRESSIONS = tuple(_EXR_COMPRESSION)


def _exr_channel_names(n: int) -> list[str]:
    if n == 3:
        return ["R", "G", "B"]
    if n == 4:
        return ["R", "G", "B", "A"]
    return [f"c{i}" for i in range(n)]


def encode_exr(layer: np.ndarray, *, compression: str = "zip", name: str = "layer") -> bytes:
    """Encode a (H, W) or (H, W, C) float32/float16/uint32 array as OpenEXR bytes."""
    import OpenEXR

    arr = np.asarray(layer)
    if arr.dtype == np.float64:
        raise InputError(
            f"layer {name!r}: dtype float64: expected float32 (convert explicitly; EXR "
            "stores float32, float16 or uint32)"
        )
    if arr.dtype not in (np.float32, np.float16, np.uint32) or arr.ndim not in (2, 3):
        raise InputError(
            f"layer {name!r} = array of shape {arr.shape} and dtype {arr.dtype}: expected "
            "(H, W) or (H, W, C) float32, float16 or uint32"
        )
    if compression not in _EXR_COMPRESSION:
        raise InputError(
            f"output.exr_compression = {compression!r}: expected one of {list(_EXR_COMPRESSION)}"
        )
    if arr.ndim == 2:
        channels = {"Y": np.ascontiguousarray(arr)}
    else:
        channels = {
            c: np.ascontiguousarray(arr[..., i])
            for i, c in enumerate(_exr_channel_names(arr.shape[2]))
        }
    header = {
        "compression": getattr(OpenEXR, _EXR_COMPRESSION[compression]),
        "type": OpenEXR.scanlineimage,
    }
    buf = io.BytesIO()
    OpenEXR.File(header, channels).write(buf)
    return buf.getvalue()


def decode_exr(data: bytes | str | os.PathLike, *, source: str | None = None) -> np.ndarray:
    """Read an EXR layer written by :func:`encode_exr` (bytes or a path) back into its
    (H, W[, C]) array; a damaged file is an :class:`InputError` naming ``source``."""
    import OpenEXR

    if not isinstance(data, bytes | bytearray):
        source = source or os.fspath(data)
        data = read_file(data, "layer file")
    try:
        with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
            chans = {k: v.pixels for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError / ValueError
        raise _damaged(source or "<EXR bytes>", "OpenEXR layer", e) from None
    if list(chans) == ["Y"]:
        return chans["Y"]
    for order in (["R", "G", "B", "A"], ["R", "G", "B"]):
        if sorted(chans) == sorted(order):
            return np.stack([chans[c] for c in order], axis=-1)
    numbered = sorted((k for k in chans if re.fullmatch(r"c\d+", k)), key=lambda k: int(k[1:]))
    if numbered and len(numbered) == len(chans):
        return np.stack([chans[c] for c in numbered], axis=-1)
    if len(chans) == 1:
        return next(iter(chans.values()))
    return np.stack([chans[c] for c in sorted(chans)], axis=-1)


# --------------------------------------------------------------------------- tables


def check_name(kind: str, name: str) -> str:
    """Validate a table/column/layer name (letters, digits, ``_ . -``; not starting with a digit)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(
            f"{kind} = {name!r}: expected letters, digits, '_', '.' or '-', "
            "starting with a letter or '_'"
        )
    return name


def _column(table: str, name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype.kind == "O":
        if all(isinstance(v, str) for v in arr.ravel()):
            arr = arr.astype(str)
        else:
            raise InputError(
                f"table {table!r} column {name!r}: object values: expected numbers, "
                "booleans or strings"
            )
    if arr.dtype.kind not in "biufU":
        raise InputError(
            f"table {table!r} column {name!r}: dtype {arr.dtype}: expected numbers, "
            "booleans or strings"
        )
    if arr.dtype.kind == "U":
        for v in arr.ravel():
            if "\n" in v or "\r" in v:
                raise InputError(f"table {table!r} column {name!r}: value {v!r} has a line break")
    return arr


def normalize_table(name: str, table: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Check a table (mapping column -> array) and flatten it to 1-D columns.

    Returns
    -------
    dict str -> (N,) ndarray
        Columns in the given order; 2-D columns expanded (see module doc).

    Raises
    ------
    InputError
        Bad names, unequal lengths, 3-D columns or unsupported dtypes.
    """
    check_name("table name", name)
    if not isinstance(table, Mapping):
        raise InputError(f"table {name!r}: {type(table).__name__}: expected a mapping column -> array")
    out: dict[str, np.ndarray] = {}
    for col, values in table.items():
        check_name(f"table {name!r} column", col)
        arr = _column(name, col, values)
        if arr.ndim == 1:
            parts = {col: arr}
        elif arr.ndim == 2:
            k = arr.shape[1]
            sfx = _SUFFIXES[:k] if k <= 4 else [str(j) for j in range(k)]
            parts = {f"{col}_{s}": arr[:, j] for j, s in enumerate(sfx)}
        else:
            raise InputError(
                f"table {name!r} column {col!r}: shape {arr.shape}: expected (N,) or (N, k)"
            )
        for c, a in parts.items():
            if c in out:
                raise InputError(f"table {name!r}: column {c!r} appears twice")
            out[c] = a
    lengths = {c: len(a) for c, a in out.items()}
    if len(set(lengths.values())) > 1:
        raise InputError(f"table {name!r}: columns of unequal length {lengths}: expected equal lengths")
    return out


def dtype_name(arr: np.ndarray) -> str:
    """The schema type of a column: ``bool``, ``int64``, ``float32``..., or ``str``."""
    return "str" if arr.dtype.kind == "U" else arr.dtype.name


def table_schema(columns: Mapping[str, np.ndarray]) -> dict[str, str]:
    """Column name -> schema type, in column order."""
    return {c: dtype_name(a) for c, a in columns.items()}


def _format_column(arr: np.ndarray) -> list[str]:
    kind = arr.dtype.kind
    if kind == "b":
        return ["true" if v else "false" for v in arr.tolist()]
    if kind in "iu":
        return [str(v) for v in arr.tolist()]
    if kind == "f":
        return [repr(v) for v in arr.astype(np.float64).tolist()]
    return [str(v) for v in arr.tolist()]


def encode_csv(columns: Mapping[str, np.ndarray]) -> bytes:
    """Encode normalized 1-D columns as CSV bytes (exact float round trip)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(columns))
    formatted = [_format_column(a) for a in columns.values()]
    w.writerows(zip(*formatted, strict=True))
    return buf.getvalue().encode("utf-8")


class SharedTable(Mapping):
    """A read-only table that several datasets write (a producer's cache holds it): its
    normalized columns, schema and CSV bytes are computed on its first write and reused.

    Parameters
    ----------
    columns : mapping str -> array
        The table, as any producer table (column -> (N,) or (N, k) array); not copied, so
        do not change the arrays afterwards.
    """

    def __init__(self, columns: Mapping[str, Any]) -> None:
        self._columns = dict(columns)
        self._encoded: dict[str, tuple[dict[str, str], bytes]] = {}

    def __getitem__(self, key: str) -> Any:
        return self._columns[key]

    def __iter__(self):
        return iter(self._columns)

    def __len__(self) -> int:
        return len(self._columns)

    def encoded(self, name: str) -> tuple[dict[str, str], bytes]:
        """(schema, CSV bytes) of the table written as ``name`` (as :func:`normalize_table`,
        :func:`table_schema` and :func:`encode_csv` give them)."""
        if name not in self._encoded:
            cols = normalize_table(name, self._columns)
            self._encoded[name] = (table_schema(cols), encode_csv(cols))
        return self._encoded[name]


def _parse(values: list[str], dtype: str | None, where: str) -> np.ndarray:
    if dtype == "str":
        return np.array(values, dtype=str)
    if dtype == "bool":
        bad = [v for v in values if v not in ("true", "false")]
        if bad:
            raise InputError(f"{where}: value {bad[0]!r}: expected true or false")
        return np.array([v == "true" for v in values], dtype=bool)
    if dtype is not None:
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise InputError(f"{where}: schema type {dtype!r}: not a numpy dtype") from None
        try:
            if dt.kind == "f":
                return np.array([float(v) if v != "" else np.nan for v in values], dtype=dt)
            return np.array([int(v) for v in values], dtype=dt)
        except ValueError as e:
            raise InputError(f"{where}: {e}: expected {dtype} values") from None
    return _infer(values)


def _infer(values: list[str]) -> np.ndarray:
    if values and all(v in ("true", "false") for v in values):
        return np.array([v == "true" for v in values], dtype=bool)
    try:
        return np.array([int(v) for v in values], dtype=np.int64)
    except ValueError:
        pass
    try:
        return np.array([float(v) if v != "" else np.nan for v in values], dtype=np.float64)
    except ValueError:
        return np.array(values, dtype=str)


def decode_csv(
    data: bytes, *, schema: Mapping[str, str] | None = None, source: str = "<csv>"
) -> dict[str, np.ndarray]:
    """Read CSV bytes into column arrays, typed by ``schema`` when given, else inferred.

    With a ``schema`` the header must list exactly its columns (in any order: the manifest
    keeps them sorted). Every CSV this module writes ends with a line break, so a file that
    does not was cut short.
    """
    try:
        rows = list(csv.reader(io.StringIO(data.decode("utf-8"))))
    except (UnicodeDecodeError, csv.Error) as e:
        raise _damaged(source, "CSV table", e) from None
    if not rows:
        raise InputError(f"{source}: empty file: expected a header row")
    if not data.endswith(b"\n"):
        raise InputError(f"{source}: the last line has no line break: the file was cut short "
                         "(truncated); lunarsim verify checks a dataset")
    header, body = rows[0], rows[1:]
    if schema is not None and sorted(header) != sorted(schema):
        raise InputError(f"{source}: header columns {header}: expected {sorted(schema)} (the manifest's "
                         "schema of this table)")
    for lineno, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise InputError(
                f"{source}: line {lineno}: {len(r)} fields: expected {len(header)} ({header})"
            )
    cols = list(zip(*body, strict=True)) if body else [() for _ in header]
    schema = schema or {}
    return {
        name: _parse(list(vals), schema.get(name), f"{source}: column {name!r}")
        for name, vals in zip(header, cols, strict=True)
    }
