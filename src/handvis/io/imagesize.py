"""An image's width and height from its header, without decoding it; and the pixel limit.

Decoding allocates width x height x 3 bytes before anything can be checked: a 1 MB
PNG of 20000 x 20000 pixels takes 1.2 GB per copy. Reading the size from the header
first lets the server and ``handvis predict`` refuse such a file before it costs
memory. Formats: PNG, JPEG, WebP, BMP, TIFF (the ones handvis accepts).

The limit is ``DEFAULT_MAX_PIXELS`` (64 megapixels, e.g. 9248 x 6936, larger than
the photos of most phones), overridden by ``$HANDVIS_MAX_PIXELS`` or ``--max-pixels``.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

from handvis.errors import ConfigError, ImageReadError

DEFAULT_MAX_PIXELS = 64_000_000
MAX_PIXELS_ENV = "HANDVIS_MAX_PIXELS"
HEADER_BYTES = 1 << 16  # enough for every format here except JPEGs with huge EXIF blocks (then the file is read)


def max_pixels_from(value: int | float | str | None = None) -> int:
    """The pixel limit: ``value`` if given, else ``$HANDVIS_MAX_PIXELS``, else the default."""
    source = "--max-pixels"
    if value is None:
        value, source = os.environ.get(MAX_PIXELS_ENV), MAX_PIXELS_ENV
    if value is None or str(value).strip() == "":
        return DEFAULT_MAX_PIXELS
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not number >= 1 or number > 1e15:
        raise ConfigError(f"must be a positive number of pixels, got {value!r}", field=source)
    return int(number)


def image_kind(data: bytes) -> str | None:
    """'png', 'jpeg', 'webp', 'bmp', 'tiff' from the first bytes, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data.startswith(b"BM"):
        return "bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    return None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from an image's first bytes, or None when the header is not readable."""
    kind = image_kind(data)
    try:
        return {"png": _png, "jpeg": _jpeg, "webp": _webp, "bmp": _bmp, "tiff": _tiff}[kind](data) if kind else None
    except (struct.error, IndexError, ValueError):
        return None


def _png(d: bytes) -> tuple[int, int] | None:
    if d[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", d[16:24])


def _jpeg(d: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 4 <= len(d):
        if d[i] != 0xFF:
            return None
        marker = d[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = struct.unpack(">H", d[i + 2:i + 4])[0]
        # SOF0..SOF15 carry the frame size; C4 (DHT), C8 (JPG) and CC (DAC) share the range but do not.
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", d[i + 5:i + 9])
            return w, h
        if marker == 0xDA:  # start of scan before any frame header: not a valid JPEG
            return None
        i += 2 + length
    return None


def _webp(d: bytes) -> tuple[int, int] | None:
    chunk = d[12:16]
    if chunk == b"VP8 ":  # lossy: 14-bit sizes after the 3-byte frame tag and the start code
        if d[23:26] != b"\x9d\x01\x2a":
            return None
        w, h = struct.unpack("<HH", d[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":  # lossless: 14-bit width-1 and height-1, packed after the 0x2f signature
        if d[20] != 0x2F:
            return None
        bits = int.from_bytes(d[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: 24-bit canvas width-1 and height-1
        return int.from_bytes(d[24:27], "little") + 1, int.from_bytes(d[27:30], "little") + 1
    return None


def _bmp(d: bytes) -> tuple[int, int] | None:
    header = struct.unpack("<I", d[14:18])[0]
    if header == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sizes
        w, h = struct.unpack("<HH", d[18:22])
        return w, h
    w, h = struct.unpack("<ii", d[18:26])
    return abs(w), abs(h)  # a negative height means top-down rows


def _tiff(d: bytes) -> tuple[int, int] | None:
    end = "<" if d[:2] == b"II" else ">"
    offset = struct.unpack(end + "I", d[4:8])[0]
    count = struct.unpack(end + "H", d[offset:offset + 2])[0]
    found: dict[int, int] = {}
    for k in range(count):
        tag, typ = struct.unpack(end + "HH", d[offset + 2 + 12 * k:offset + 6 + 12 * k])
        if tag in (256, 257):  # ImageWidth, ImageLength: SHORT (3) or LONG (4)
            fmt = end + ("H" if typ == 3 else "I")
            found[tag] = struct.unpack(fmt, d[offset + 10 + 12 * k:offset + 10 + 12 * k + struct.calcsize(fmt)])[0]
    if 256 in found and 257 in found:
        return found[256], found[257]
    return None


def check_pixels(data: bytes, max_pixels: int, *, name: str | Path | None = None,
                 hint: str = "--max-pixels") -> tuple[int, int]:
    """(width, height) of an encoded image, or ImageReadError if it is unreadable or larger than allowed."""
    size = image_size(data)
    if size is None:
        raise ImageReadError("not a readable image (no PNG, JPEG, WebP, BMP or TIFF header with a size)",
                             path=name)
    w, h = size
    if w <= 0 or h <= 0:
        raise ImageReadError(f"the header says {w}x{h} pixels", path=name)
    if w * h > max_pixels:
        raise ImageReadError(f"the image is {w}x{h} = {w * h / 1e6:.3g} megapixels; the limit is "
                             f"{max_pixels / 1e6:.3g} ({hint} or ${MAX_PIXELS_ENV})", path=name)
    return size


def read_header(path: str | Path, nbytes: int = HEADER_BYTES) -> bytes:
    """The first ``nbytes`` of a file (ImageReadError when it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(nbytes)
    except OSError as exc:
        raise ImageReadError(f"cannot read the file ({exc.strerror})", path=path) from None
