"""PNG chunks for tests that build or damage PNG files on purpose."""

from __future__ import annotations

import struct
import zlib


def png_chunk(ctype: bytes, body: bytes) -> bytes:
    """One chunk: length, type, body and its CRC."""
    return struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", zlib.crc32(ctype + body))


def png_chunks(png: bytes) -> list[bytes]:
    """The chunks of a PNG file after its 8-byte signature, each whole (length to CRC)."""
    pos, out = 8, []
    while pos < len(png):
        n = struct.unpack(">I", png[pos:pos + 4])[0]
        out.append(png[pos:pos + 12 + n])
        pos += 12 + n
    return out
