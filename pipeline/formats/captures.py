"""Packet captures (pcap, pcapng) of ASTERIX over UDP or straight over IEEE 802.3 + 802.2 LLC: the UDP payloads, where they sit in
the file, when they were captured, and which are identical copies from the second LAN.

Written by hand (about 150 lines): the pure-Python pcap libraries (dpkt, scapy) parse
packets into objects, which costs more than the ASTERIX decoding itself, and do not
say at which byte of the file a broken packet sits; here a payload is just an
(offset, length) into the file's bytes, which the decoder reads in place.

Link layers: Ethernet II (with 802.1Q/802.1ad tags) and IEEE 802.3 (a length where the
ethertype would be: an LLC header follows; SNAP leads on to an ethertype, any other
DSAP/SSAP is ASTERIX straight over LLC, as older radar LANs send it), Linux cooked v1
and v2, raw IP, BSD loopback. Network: IPv4 (fragments are not reassembled: rejected) and IPv6
without extension headers. Anything else is a reject with its offset and reason.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

PCAP_MAGICS = {b"\xd4\xc3\xb2\xa1": ("<", 1e-6), b"\xa1\xb2\xc3\xd4": (">", 1e-6),
               b"\x4d\x3c\xb2\xa1": ("<", 1e-9), b"\xa1\xb2\x3c\x4d": (">", 1e-9)}
PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"


@dataclass
class Capture:
    """UDP payloads in file order: offset and length into the file, capture time (Unix s),
    and for a dual-LAN copy the offset of the payload it repeats (else -1)."""

    offsets: list[int] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    copy_of: list[int] = field(default_factory=list)
    rejects: list[tuple[int, str]] = field(default_factory=list)
    n_packets: int = 0

    def payloads(self) -> list[tuple[int, int]]:
        return list(zip(self.offsets, self.lengths))


def is_capture(head: bytes) -> bool:
    return head[:4] in PCAP_MAGICS or head[:4] == PCAPNG_MAGIC


def read_capture(data: bytes, copy_window_s: float = 5.0) -> Capture:
    """All UDP payloads of a pcap or pcapng capture held in ``data``."""
    cap = Capture()
    if data[:4] == PCAPNG_MAGIC:
        _pcapng(data, cap)
    else:
        _pcap(data, cap)
    _mark_copies(data, cap, copy_window_s)
    return cap


def _pcap(data: bytes, cap: Capture) -> None:
    if len(data) < 24:
        cap.rejects.append((0, f"pcap global header cut short ({len(data)} of 24 bytes)"))
        return
    order, tick = PCAP_MAGICS[data[:4]]
    (linktype,) = struct.unpack_from(order + "I", data, 20)
    linktype &= 0x0FFFFFFF
    p, end = 24, len(data)
    head = struct.Struct(order + "IIII")
    while p < end:
        if end - p < 16:
            cap.rejects.append((p, f"capture cut short: {end - p} byte(s) of a 16-byte packet header"))
            return
        sec, frac, incl, orig = head.unpack_from(data, p)
        if p + 16 + incl > end:
            cap.rejects.append((p, f"capture cut short: packet says {incl} bytes, {end - p - 16} remain"))
            return
        cap.n_packets += 1
        _packet(data, p + 16, incl, orig, linktype, sec + frac * tick, p, cap)
        p += 16 + incl


def _pcapng(data: bytes, cap: Capture) -> None:
    p, end = 0, len(data)
    order = "<"
    links: list[tuple[int, float]] = []  # per interface: (linktype, seconds per tick)
    while p < end:
        if end - p < 12:
            cap.rejects.append((p, f"capture cut short: {end - p} byte(s) of a pcapng block header"))
            return
        if data[p:p + 4] == PCAPNG_MAGIC:  # section header: its byte-order magic sets the order
            order = "<" if data[p + 8:p + 12] == b"\x4d\x3c\x2b\x1a" else ">"
            links = []
        btype, blen = struct.unpack_from(order + "II", data, p)
        if blen < 12 or blen % 4 or p + blen > end:
            cap.rejects.append((p, f"capture cut short or corrupt: pcapng block of type {btype:#x} says {blen} bytes, {end - p} remain"))
            return
        body = p + 8
        if btype == 1:  # interface description
            linktype = struct.unpack_from(order + "H", data, body)[0]
            links.append((linktype, _tsresol(data, body + 8, p + blen - 4, order)))
        elif btype == 6:  # enhanced packet
            iface, hi, lo, incl, orig = struct.unpack_from(order + "IIIII", data, body)
            cap.n_packets += 1
            if iface >= len(links):
                cap.rejects.append((p, f"packet on interface {iface}, which no interface block describes"))
            elif body + 20 + incl > p + blen - 4:
                cap.rejects.append((p, f"packet says {incl} bytes, more than its block holds"))
            else:
                linktype, tick = links[iface]
                _packet(data, body + 20, incl, orig, linktype, ((hi << 32) | lo) * tick, p, cap)
        elif btype == 3:  # simple packet: no time stamp
            cap.n_packets += 1
            (orig,) = struct.unpack_from(order + "I", data, body)
            incl = min(orig, blen - 16)
            if links:
                _packet(data, body + 4, incl, orig, links[0][0], float("nan"), p, cap)
        p += blen


def _tsresol(data: bytes, p: int, end: int, order: str) -> float:
    """if_tsresol of an interface description block's options (default microseconds)."""
    while p + 4 <= end:
        code, length = struct.unpack_from(order + "HH", data, p)
        if code == 0:
            break
        if code == 9 and length >= 1:
            v = data[p + 4]
            return 2.0 ** -(v & 0x7F) if v & 0x80 else 10.0 ** -v
        p += 4 + (length + 3) // 4 * 4
    return 1e-6


def _packet(data: bytes, p: int, incl: int, orig: int, linktype: int, ts: float, at: int, cap: Capture) -> None:
    """Find the ASTERIX payload of one captured packet: UDP, or straight over 802.3/LLC (``at``:
    the packet record's offset, for rejects)."""
    end = p + incl
    if linktype == 1:  # Ethernet
        if incl < 14:
            return cap.rejects.append((at, "packet shorter than an Ethernet header"))
        ethertype, q = struct.unpack_from(">H", data, p + 12)[0], p + 14
        while ethertype in (0x8100, 0x88A8) and q + 4 <= end:
            ethertype, q = struct.unpack_from(">H", data, q + 2)[0], q + 4
        if ethertype <= 1500:  # IEEE 802.3: a length, then an 802.2 LLC header
            ethertype, q, end = _llc(data, q, ethertype, end, at, ts, cap)
            if ethertype is None:
                return None
    elif linktype == 113:  # Linux cooked v1
        ethertype, q = (struct.unpack_from(">H", data, p + 14)[0], p + 16) if incl >= 16 else (0, end)
    elif linktype == 276:  # Linux cooked v2
        ethertype, q = (struct.unpack_from(">H", data, p)[0], p + 20) if incl >= 20 else (0, end)
    elif linktype in (101, 228, 229, 12, 14):  # raw IP
        ethertype, q = (0x0800 if incl and data[p] >> 4 == 4 else 0x86DD), p
    elif linktype == 0:  # BSD loopback: 4-byte family
        family = (data[p] or data[p + 3]) if incl >= 4 else 0
        ethertype, q = (0x0800 if family == 2 else 0x86DD if family in (10, 24, 28, 30) else family), p + 4
    else:
        return cap.rejects.append((at, f"link type {linktype} not supported (Ethernet, Linux cooked, raw IP, loopback are)"))
    if ethertype == 0x0800:
        if end - q < 20 or data[q] >> 4 != 4:
            return cap.rejects.append((at, "IPv4 header cut short"))
        ihl = (data[q] & 0x0F) * 4
        proto = data[q + 9]
        flags_frag = struct.unpack_from(">H", data, q + 6)[0]
        if proto != 17:
            return cap.rejects.append((at, f"not UDP (IP protocol {proto})"))
        if flags_frag & 0x3FFF:
            return cap.rejects.append((at, "IPv4 fragment: fragmented datagrams are not reassembled"))
        q += ihl
    elif ethertype == 0x86DD:
        if end - q < 40:
            return cap.rejects.append((at, "IPv6 header cut short"))
        if data[q + 6] != 17:
            return cap.rejects.append((at, f"not UDP (IPv6 next header {data[q + 6]})"))
        q += 40
    else:
        return cap.rejects.append((at, f"not IP (ethertype {ethertype:#06x})"))
    if end - q < 8:
        return cap.rejects.append((at, "UDP header cut short"))
    ulen = struct.unpack_from(">H", data, q + 4)[0]
    if ulen < 8:
        return cap.rejects.append((at, f"UDP length field says {ulen}"))
    if q + ulen > end:
        why = f"captured only {incl} of {orig} bytes (snap length)" if incl < orig else "UDP length field exceeds the packet"
        return cap.rejects.append((at, f"UDP payload incomplete: {why}"))
    cap.offsets.append(q + 8)
    cap.lengths.append(ulen - 8)
    cap.times.append(ts)
    cap.copy_of.append(-1)


def _llc(data: bytes, q: int, length: int, end: int, at: int, ts: float, cap: Capture):
    """After an 802.3 length field: (ethertype, offset, end) of a SNAP-encapsulated packet, or
    (None, ...) when the frame is ASTERIX straight over LLC (its payload is recorded here)
    or cannot be read (a reject)."""
    if q + length > end:
        cap.rejects.append((at, f"802.3 frame says {length} bytes, {end - q} captured (snap length or a wrong length)"))
        return None, q, end
    end = q + length  # the rest is Ethernet padding
    if length < 3:
        cap.rejects.append((at, f"802.3 frame of {length} bytes has no LLC header"))
        return None, q, end
    dsap, ssap, control = data[q], data[q + 1], data[q + 2]
    if dsap == ssap == 0xAA and length >= 8:  # SNAP: OUI and an ethertype follow
        return struct.unpack_from(">H", data, q + 6)[0], q + 8, end
    llc = 3 if control & 3 == 3 else 4  # unnumbered frames have a 1-byte control field
    if length - llc < 3:
        cap.rejects.append((at, f"802.3/LLC frame (DSAP {dsap:#04x}) of {length} bytes carries no data block"))
        return None, q, end
    cap.offsets.append(q + llc)
    cap.lengths.append(length - llc)
    cap.times.append(ts)
    cap.copy_of.append(-1)
    return None, q, end


def _mark_copies(data: bytes, cap: Capture, window_s: float) -> None:
    """A payload identical to one seen within ``window_s`` before it is a copy (dual-LAN feeds)."""
    seen: dict[bytes, tuple[float, int]] = {}
    for i, (off, n, ts) in enumerate(zip(cap.offsets, cap.lengths, cap.times)):
        key = data[off:off + n]
        earlier = seen.get(key)
        if earlier is not None and (abs(ts - earlier[0]) <= window_s or ts != ts):
            cap.copy_of[i] = earlier[1]
        else:
            seen[key] = (ts, off)
        if len(seen) > 200_000:  # bound the memory: forget what is older than the window
            seen = {k: v for k, v in seen.items() if ts - v[0] <= window_s}


def write_pcap(payloads: list[bytes], times: list[float], lans: int = 1, lan_delay_s: float = 0.0005,
               llc: bool = False) -> bytes:
    """A classic pcap of the payloads as UDP/IPv4 over Ethernet (``llc``: straight over 802.3 +
    LLC, DSAP/SSAP 0x9C, unnumbered information); with ``lans=2`` each payload is sent twice,
    from two source addresses (a dual-LAN feed), the second copy ``lan_delay_s`` later."""
    out = bytearray(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1))
    for payload, ts in zip(payloads, times):
        for lan in range(lans):
            udp = struct.pack(">HHHH", 20100 + lan, 21100 + lan, 8 + len(payload), 0) + payload
            ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, 17, 0,
                             bytes((10, 0, lan, 1)), bytes((232, 1 + lan, 1, 1))) + udp
            frame = bytes(6) + bytes((2, 0, 0, 0, 0, lan)) + b"\x08\x00" + ip
            if llc:
                body = bytes((0x9C, 0x9C, 0x03)) + payload
                frame = bytes(6) + bytes((2, 0, 0, 0, 0, lan)) + len(body).to_bytes(2, "big") + body
                frame += bytes(max(0, 60 - len(frame)))  # Ethernet pads short frames
            sec, usec = divmod(int(round((ts + lan * lan_delay_s) * 1e6)), 1_000_000)
            out += struct.pack("<IIII", sec, usec, len(frame), len(frame)) + frame
    return bytes(out)
