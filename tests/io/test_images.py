"""Reading frames: sound files decode, damaged ones are one clear line naming the file, and no
decoder (libpng, libjpeg, OpenCV's log) prints anything to the process's stderr."""

from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np
import pytest

from endo3d.io.errors import InputError
from endo3d.io.images import MAX_IMAGE_PIXELS, _decoder_messages_dropped, read_image, write_png
from png_chunks import png_chunk, png_chunks


def _picture(shape, dtype=np.uint8) -> np.ndarray:
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    base = 0.5 + 0.5 * np.sin(x / 5.0) * np.cos(y / 7.0)
    img = base if len(shape) == 2 else np.stack([base, base[::-1], base[:, ::-1], 1 - base][:shape[2]], -1)
    return (img * np.iinfo(dtype).max).astype(dtype)


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def _jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()




def _bad_idat_valid_crc(png: bytes) -> bytes:
    """Damage inside the image data with the chunk's CRC recomputed: only the decoder can tell."""
    c = png_chunks(png)
    body = bytearray(c[1][8:-4])
    body[len(body) // 2:len(body) // 2 + 8] = b"\xff" * 8
    return png[:8] + c[0] + png_chunk(b"IDAT", bytes(body)) + b"".join(c[2:])


def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


PNG = _png(_picture((32, 48, 3)))
JPEG = _jpeg(_picture((32, 48, 3)))

# (name, bytes, the message's words); the PNGs made libpng or OpenCV's log print to stderr before
DAMAGED = [
    ("truncated.png", PNG[:len(PNG) // 2], "truncated PNG (ends inside chunk IDAT)"),
    ("in_ihdr.png", PNG[:20], "truncated PNG (ends inside chunk IHDR)"),
    ("no_iend.png", PNG[:-12], "truncated PNG (ends after chunk IDAT, before IEND)"),
    ("signature.png", PNG[:6], "truncated PNG (ends inside the signature)"),
    ("crc.png", _flip(PNG, len(PNG) // 2), "corrupt PNG (CRC error in chunk IDAT)"),
    ("ihdr_twice.png", PNG[:8] + png_chunks(PNG)[0] + PNG[8:], "corrupt PNG (a second IHDR chunk)"),
    ("idat_first.png", PNG[:8] + png_chunks(PNG)[1] + png_chunks(PNG)[0] + png_chunks(PNG)[2],
     "corrupt PNG (the first chunk is IDAT, not IHDR)"),
    ("bad_data.png", _bad_idat_valid_crc(PNG), "corrupt PNG (its image data does not decode)"),
    ("text_mode.png", PNG.replace(b"\r\n", b"\n", 1), "corrupt PNG (damaged signature"),
    ("truncated.jpg", JPEG[:len(JPEG) * 2 // 3], "truncated JPEG (ends inside the scan data, before the EOI marker)"),
    ("header_only.jpg", JPEG[:300], "truncated JPEG (ends inside"),
    ("no_eoi.jpg", JPEG[:-2], "truncated JPEG"),
    ("garbage.jpg", b"\xff\xd8" + bytes(range(256)), "corrupt JPEG (no marker at byte 2)"),
    ("empty.png", b"", "the file is empty"),
    ("text.png", b"not an image", "neither a PNG nor a JPEG file"),
]


@pytest.mark.parametrize("name,data,words", DAMAGED, ids=[d[0] for d in DAMAGED])
def test_damaged_files_are_one_line_naming_them_and_print_nothing(tmp_path, capfd, name, data, words):
    path = tmp_path / name
    path.write_bytes(data)
    capfd.readouterr()
    with pytest.raises(InputError) as e:
        read_image(path)
    out, err = capfd.readouterr()
    assert err == "" and out == "", (out, err)
    msg = str(e.value)
    assert msg.startswith(f"{path}: not a readable image: {words}") and "\n" not in msg, msg


def test_damage_inside_jpeg_scan_data_decodes_silently(tmp_path, capfd):
    """A JPEG's entropy-coded data has no checksum: damage there decodes (to wrong pixels), and
    libjpeg's complaint ("Corrupt JPEG data: ...") stays off the terminal."""
    sos = JPEG.index(b"\xff\xda")
    path = tmp_path / "flipped.jpg"
    path.write_bytes(_flip(_flip(JPEG, sos + 40), sos + 43))
    capfd.readouterr()
    img = read_image(path)
    assert img.shape == (32, 48, 3) and img.dtype == np.uint8
    assert capfd.readouterr() == ("", "")


def test_a_header_stating_a_huge_image_is_refused_before_decoding(tmp_path):
    c = png_chunks(PNG)
    ihdr = bytearray(c[0][8:-4])
    ihdr[0:8] = struct.pack(">II", 60000, 60000)
    path = tmp_path / "huge.png"
    path.write_bytes(PNG[:8] + png_chunk(b"IHDR", bytes(ihdr)) + b"".join(c[1:]))
    with pytest.raises(InputError, match=rf"huge.png: not a readable image: too large \(60000x60000; .*{MAX_IMAGE_PIXELS}"):
        read_image(path)
    sof = JPEG.index(b"\xff\xc0")
    big = bytearray(JPEG)
    big[sof + 5:sof + 9] = struct.pack(">HH", 65000, 65000)
    path = tmp_path / "huge.jpg"
    path.write_bytes(bytes(big))
    with pytest.raises(InputError, match="huge.jpg: not a readable image: too large"):
        read_image(path)


@pytest.mark.parametrize("shape,dtype", [((32, 48), np.uint8), ((32, 48), np.uint16), ((32, 48, 3), np.uint8),
                                         ((32, 48, 3), np.uint16)])
def test_sound_png_round_trip(tmp_path, shape, dtype):
    img = _picture(shape, dtype)
    write_png(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png", expect_size=(48, 32))
    assert back.dtype == dtype and np.array_equal(back, img)


def test_alpha_is_dropped_and_jpeg_and_palette_files_read(tmp_path):
    bgra = _picture((32, 48, 4))
    (tmp_path / "a.png").write_bytes(_png(bgra))
    assert np.array_equal(read_image(tmp_path / "a.png"), bgra[..., 2::-1])
    (tmp_path / "b.jpg").write_bytes(JPEG)
    assert read_image(tmp_path / "b.jpg").shape == (32, 48, 3)
    idx = (np.arange(32 * 48).reshape(32, 48) % 4).astype(np.uint8)
    raw = b"".join(b"\x00" + row.tobytes() for row in idx)
    palette = bytes([0, 0, 0, 255, 0, 0, 0, 255, 0, 0, 0, 255])
    ihdr = png_chunk(b"IHDR", struct.pack(">IIBBBBB", 48, 32, 8, 3, 0, 0, 0))
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n" + ihdr + png_chunk(b"PLTE", palette)
                                     + png_chunk(b"IDAT", zlib.compress(raw)) + png_chunk(b"IEND", b""))
    rgb = read_image(tmp_path / "c.png")
    assert rgb.shape == (32, 48, 3) and rgb[0, 1].tolist() == [255, 0, 0] and rgb[0, 2].tolist() == [0, 255, 0]


def test_missing_and_folder(tmp_path):
    with pytest.raises(InputError, match="none.png: no such file"):
        read_image(tmp_path / "none.png")
    with pytest.raises(InputError, match="no such file"):
        read_image(tmp_path)
    with pytest.raises(InputError, match="expected 10x10"):
        (tmp_path / "a.jpg").write_bytes(JPEG)
        read_image(tmp_path / "a.jpg", expect_size=(10, 10))


def test_the_decode_drops_only_the_decoders_lines_and_restores_the_log_level(capfd):
    """What reaches stderr during a decode that is not a decoder's (another thread's output) is kept."""
    level = cv2.utils.logging.getLogLevel()
    capfd.readouterr()
    with _decoder_messages_dropped():
        assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_SILENT
        os.write(2, b"libpng error: IDAT: invalid distance too far back\nanother thread's line\n"
                    b"Corrupt JPEG data: bad Huffman code\n[ WARN:0@1.0] global grfmt_png.cpp:1 x\n")
    assert capfd.readouterr().err == "another thread's line\n"
    assert cv2.utils.logging.getLogLevel() == level
