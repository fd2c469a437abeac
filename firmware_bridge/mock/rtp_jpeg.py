"""JPEG frames as RTP packets (RFC 3550 headers, RFC 2435 JPEG payload), for the mock RTSP server.

RFC 2435 sends only what a decoder cannot assume: the frame's size, its chroma sampling (type 0: 4:2:2,
type 1: 4:2:0), its quantization tables (in-band, Q = 255) and the entropy-coded scan. The receiver
rebuilds the JPEG headers with the *standard* Huffman tables, so a frame must be a baseline JPEG made
with them (OpenCV's and libjpeg's default; not "optimized" Huffman tables), 8-bit, three components,
without restart markers, at most 2040 px a side. `jpeg_parts` refuses anything else, naming what.

    for packet in packetize(jpeg_bytes, seq=0, timestamp=0, ssrc=1): ...
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

PAYLOAD_TYPE = 26  # RFC 3551: JPEG, 90 kHz clock
CLOCK_HZ = 90_000
MAX_PAYLOAD = 1400  # bytes of JPEG data a packet (fits an Ethernet MTU over UDP; TCP would take more)


class JpegPayloadError(ValueError):
    """A JPEG that RFC 2435 cannot carry as it is."""


@dataclass(frozen=True)
class JpegParts:
    """What RFC 2435 sends of one JPEG."""

    type: int  # 0: 4:2:2, 1: 4:2:0
    width: int
    height: int
    tables: bytes  # the luma then the chroma quantization table, 64 bytes each, in zigzag order
    scan: bytes  # the entropy-coded data after the SOS header, without the EOI marker


def jpeg_parts(jpeg: bytes) -> JpegParts:
    """Split a baseline JPEG into the parts RFC 2435 sends; JpegPayloadError where it cannot carry it."""
    if jpeg[:2] != b"\xff\xd8":
        raise JpegPayloadError("not a JPEG (no SOI marker)")
    tables: dict[int, bytes] = {}
    size = sampling = None
    at = 2
    while at + 4 <= len(jpeg):
        if jpeg[at] != 0xFF:
            raise JpegPayloadError(f"no marker at byte {at}")
        marker = jpeg[at + 1]
        length = struct.unpack(">H", jpeg[at + 2:at + 4])[0]
        segment = jpeg[at + 4:at + 2 + length]
        if marker == 0xDB:  # DQT: one or more tables, each a precision/id byte and 64 values
            for i in range(0, len(segment), 65):
                if segment[i] >> 4:
                    raise JpegPayloadError("16-bit quantization tables are not carried")
                tables[segment[i] & 0x0F] = segment[i + 1:i + 65]
        elif marker in (0xC1, 0xC2, 0xC3) or (0xC5 <= marker <= 0xCF and marker != 0xCC):
            raise JpegPayloadError(f"SOF marker 0x{marker:02X}: only baseline JPEG (SOF0) is carried")
        elif marker == 0xC0:
            precision, height, width, count = struct.unpack(">BHHB", segment[:6])
            if precision != 8 or count != 3:
                raise JpegPayloadError(f"{precision}-bit, {count} components: 8-bit colour is carried")
            sampling = segment[7]  # the luma component's h/v factors
            size = (width, height)
        elif marker == 0xDD:
            raise JpegPayloadError("restart markers (DRI) are not carried")
        elif marker == 0xDA:  # SOS: the scan runs to the EOI marker at the end
            scan = jpeg[at + 2 + length:]
            if scan[-2:] == b"\xff\xd9":
                scan = scan[:-2]
            break
        at += 2 + length
    else:
        raise JpegPayloadError("no scan (SOS) found")
    if size is None or sampling not in (0x21, 0x22):
        raise JpegPayloadError(f"luma sampling {sampling!r}: only 4:2:2 (0x21) and 4:2:0 (0x22) are carried")
    if sorted(tables) != [0, 1]:
        raise JpegPayloadError(f"quantization tables {sorted(tables)}: one luma and one chroma table "
                               f"are needed")
    width, height = size
    if width % 8 or height % 8 or not 0 < width <= 2040 or not 0 < height <= 2040:
        raise JpegPayloadError(f"{width}x{height}: sides must be multiples of 8 up to 2040 px")
    return JpegParts(0 if sampling == 0x21 else 1, width, height, tables[0] + tables[1], scan)


def packetize(jpeg: bytes, seq: int, timestamp: int, ssrc: int) -> list[bytes]:
    """One frame's RTP packets (sequence numbers `seq`, `seq + 1`, …; the marker bit on the last)."""
    parts = jpeg_parts(jpeg)
    packets = []
    offset = 0
    while offset < len(parts.scan) or not packets:
        chunk = parts.scan[offset:offset + MAX_PAYLOAD]
        last = offset + len(chunk) >= len(parts.scan)
        rtp = struct.pack(">BBHII", 0x80, (0x80 if last else 0) | PAYLOAD_TYPE, (seq + len(packets)) & 0xFFFF,
                          timestamp & 0xFFFFFFFF, ssrc)
        # the main JPEG header: type-specific 0, 24-bit fragment offset, type, Q, width/8, height/8
        header = struct.pack(">I", offset & 0xFFFFFF) + bytes([parts.type, 255, parts.width // 8,
                                                               parts.height // 8])
        if offset == 0:  # Q = 255: the tables travel in the first packet of every frame
            header += struct.pack(">BBH", 0, 0, len(parts.tables)) + parts.tables
        packets.append(rtp + header + chunk)
        offset += len(chunk)
    return packets
