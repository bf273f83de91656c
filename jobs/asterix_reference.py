#!/usr/bin/env python3
"""Independent reference decoding of ASTERIX CAT048 / CAT034 recordings.

The decoding is done entirely by the third-party ``asterix_decoder`` package
(CroatiaControl's C++ decoder, PyPI ``asterix_decoder==0.7.11``, which ships the
category definitions ``asterix_cat048_1_21.xml`` and ``asterix_cat034_1_27.xml``).
Nothing is imported from this repository's ``pipeline`` package, so the output
can be used to check our own decoder field by field.

Run it with the separate venv that has the package installed::

    python3 -m venv /work/astx-venv
    /work/astx-venv/bin/pip install asterix_decoder==0.7.11
    /work/astx-venv/bin/python jobs/asterix_reference.py INPUT OUTPUT.csv.gz

INPUT is either
  * a classic libpcap file (``.pcap``; not pcapng).  Ethernet (optionally with
    802.1Q tags), Linux cooked (SLL) or raw-IP link types; IPv4/UDP only, non-first
    IP fragments are skipped and counted.  Each UDP payload (one or more
    ASTERIX data blocks) is decoded with one ``asterix.parse(payload)`` call.
    ALL packets are kept: identical datagrams received on both LANs of a
    dual-LAN feed appear twice in the output (no de-duplication).
  * anything else is treated as a raw file of concatenated data blocks and is
    decoded with one ``asterix.parse(whole_file)`` call.

The output is a gzip'd CSV (deterministic: gzip mtime 0), one row per record
returned by asterix_decoder, in file order.  A summary (packets, duplicates,
records per category and radar, CAT034 rotation periods and site positions,
differences between the LANs) is printed to stdout.  Note: the decoder itself
prints its error messages (e.g. "Wrong Asterix data length") to stdout too.

Columns and the asterix_decoder keys they come from (``rec`` is one dict of the
list returned by ``asterix.parse(data, verbose=False)``; every value is
``rec[ITEM][FIELD]['val']`` and is written as decoded, i.e. with the decoder's
own scaling; an absent item gives an empty cell):

  packet            0-based pcap packet index (0 for raw input)        [not decoder]
  packet_ts         pcap timestamp, seconds since epoch (empty for raw) [not decoder]
  block_in_packet   0-based data block index within the UDP payload / raw file.
                    The decoder does not report block boundaries, so records
                    are assigned to blocks by walking the 3-byte block headers
                    (CAT, LEN) and summing the decoder's ``rec['len']``
                    (record length) until LEN-3 bytes are accounted for.
  record_in_block   0-based record index within that block               [not decoder]
  category          rec['category']
  sac, sic          rec['I010']['SAC'], rec['I010']['SIC']              (CAT048 and CAT034)
  tod_s             CAT048: rec['I140']['ToD'];  CAT034: rec['I030']['ToD']   (s)
  typ               rec['I020']['TYP']                                 (CAT048 only)
  rho_nm            rec['I040']['RHO']                                 (CAT048, NM)
  theta_deg         rec['I040']['THETA']                               (CAT048, deg)
  mode3a            rec['I070']['Mode3A'] (decoder gives a 4-digit octal string;
                    an int would be formatted '%04o')
  m3a_v, m3a_g, m3a_l  rec['I070']['V'], ['G'], ['L']
  fl                rec['I090']['FL']                                  (CAT048, FL)
  fl_v, fl_g        rec['I090']['V'], rec['I090']['G']
  address           rec['I220']['ACAddr'] (hex string, upper-cased, zero-padded to 6)
  track_number      rec['I161']['Tn']
  msg_type          rec['I000']['MsgTyp']                              (CAT034 only)
  sector_deg        rec['I020']['Azi']                                 (CAT034, deg)
  rotation_s        rec['I041']['RotS']                                (CAT034, s)
  site_height_m     rec['I120']['Height']                              (CAT034, m)
  site_lat_deg      rec['I120']['LAT']                                 (CAT034, deg)
  site_lon_deg      rec['I120']['Lon']                                 (CAT034, deg)

Records of other categories get the position columns, category and (if the
decoder gives an I010 with SAC/SIC) sac/sic; all other cells stay empty.

Known decoder quirks (asterix_decoder 0.7.11 definitions, not the spec):
  * I034/120 LAT/Lon use the rounded scale 0.00002145767 instead of 180/2**23
    (2.1457672119e-05): up to ~1e-8 relative, i.e. ~0.5 m at 43 deg latitude.
  * I034/120 Height is decoded as UNSIGNED (spec: two's complement).
  * A block whose LEN runs past the end of the data is decoded on what is
    there; a record that cannot be decoded comes back as a stub without items
    (rec['hexdata'] is None), consuming the rest of its block.
  * Floats are written with Python repr(), i.e. exactly the double returned.
"""

import argparse
import collections
import csv
import gzip
import io
import socket
import statistics
import struct
import sys
import time

import asterix

COLUMNS = [
    "packet", "packet_ts", "block_in_packet", "record_in_block", "category",
    "sac", "sic", "tod_s", "typ", "rho_nm", "theta_deg",
    "mode3a", "m3a_v", "m3a_g", "m3a_l", "fl", "fl_v", "fl_g",
    "address", "track_number",
    "msg_type", "sector_deg", "rotation_s",
    "site_height_m", "site_lat_deg", "site_lon_deg",
]

# column -> (item, field) per category; values are taken as decoded.
FIELD_MAP = {
    48: {
        "sac": ("I010", "SAC"), "sic": ("I010", "SIC"),
        "tod_s": ("I140", "ToD"), "typ": ("I020", "TYP"),
        "rho_nm": ("I040", "RHO"), "theta_deg": ("I040", "THETA"),
        "mode3a": ("I070", "Mode3A"), "m3a_v": ("I070", "V"),
        "m3a_g": ("I070", "G"), "m3a_l": ("I070", "L"),
        "fl": ("I090", "FL"), "fl_v": ("I090", "V"), "fl_g": ("I090", "G"),
        "address": ("I220", "ACAddr"), "track_number": ("I161", "Tn"),
    },
    34: {
        "sac": ("I010", "SAC"), "sic": ("I010", "SIC"),
        "tod_s": ("I030", "ToD"), "msg_type": ("I000", "MsgTyp"),
        "sector_deg": ("I020", "Azi"), "rotation_s": ("I041", "RotS"),
        "site_height_m": ("I120", "Height"), "site_lat_deg": ("I120", "LAT"),
        "site_lon_deg": ("I120", "Lon"),
    },
}
DEFAULT_MAP = {"sac": ("I010", "SAC"), "sic": ("I010", "SIC")}


# --------------------------------------------------------------------------
# classic pcap reading (struct only)
# --------------------------------------------------------------------------

def read_pcap(path):
    """Yield (index, ts_text, ts_float, payload_or_None, info) per packet.

    info is a dict with src/dst/sport/dport for UDP packets, or
    {'skip': reason} when no UDP payload could be extracted.
    """
    with open(path, "rb") as f:
        data = f.read()
    magic = data[:4]
    if magic in (b"\xd4\xc3\xb2\xa1", b"\x4d\x3c\xb2\xa1"):
        endian = "<"
    elif magic in (b"\xa1\xb2\xc3\xd4", b"\xa1\xb2\x3c\x4d"):
        endian = ">"
    else:
        raise SystemExit("%s: not a classic pcap file (pcapng is not supported)" % path)
    nano = magic in (b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")
    linktype = struct.unpack(endian + "I", data[20:24])[0] & 0x0FFFFFFF
    rec_hdr = struct.Struct(endian + "IIII")
    pos, idx = 24, 0
    while pos + 16 <= len(data):
        sec, frac, incl, _orig = rec_hdr.unpack_from(data, pos)
        pos += 16
        frame = data[pos:pos + incl]
        pos += incl
        if nano:
            ts_text = "%d.%09d" % (sec, frac)
        else:
            ts_text = "%d.%06d" % (sec, frac)
        payload, info = _udp_payload(frame, linktype)
        yield idx, ts_text, float(ts_text), payload, info
        idx += 1


def _udp_payload(frame, linktype):
    if linktype == 1:                 # Ethernet
        off, ethertype = 14, struct.unpack_from(">H", frame, 12)[0] if len(frame) >= 14 else 0
        while ethertype in (0x8100, 0x88A8) and len(frame) >= off + 4:
            ethertype = struct.unpack_from(">H", frame, off + 2)[0]
            off += 4
    elif linktype == 113:             # Linux cooked capture (SLL)
        off = 16
        ethertype = struct.unpack_from(">H", frame, 14)[0] if len(frame) >= 16 else 0
    elif linktype in (12, 14, 101, 228):  # raw IP / raw IPv4
        off, ethertype = 0, 0x0800
    else:
        return None, {"skip": "linktype %d" % linktype}
    if ethertype != 0x0800:
        return None, {"skip": "ethertype 0x%04x" % ethertype}
    ip = frame[off:]
    if len(ip) < 20 or ip[0] >> 4 != 4:
        return None, {"skip": "not IPv4"}
    ihl = (ip[0] & 0x0F) * 4
    total_len = struct.unpack_from(">H", ip, 2)[0]
    flags_frag = struct.unpack_from(">H", ip, 6)[0]
    if ip[9] != 17:
        return None, {"skip": "IP proto %d" % ip[9]}
    if flags_frag & 0x3FFF:           # MF set or offset != 0
        return None, {"skip": "IP fragment"}
    ip = ip[:total_len]               # drop Ethernet padding
    udp = ip[ihl:]
    if len(udp) < 8:
        return None, {"skip": "short UDP"}
    sport, dport, ulen = struct.unpack_from(">HHH", udp, 0)
    info = {"src": socket.inet_ntoa(ip[12:16]), "dst": socket.inet_ntoa(ip[16:20]),
            "sport": sport, "dport": dport}
    return bytes(udp[8:ulen]), info


# --------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------

def block_indices(data, records):
    """Assign each decoder record to a data block; return list of (block, rec_in_block).

    Walks the block headers the way the decoder does (stop at LEN <= 3 or
    fewer than 4 bytes left; a LEN past the end is cut to what is there) and
    consumes the decoder's record lengths ('len') block by block.
    Returns None if the record lengths do not add up (should not happen).
    """
    out, pos, r, blk = [], 0, 0, 0
    while len(data) - pos > 3 and r < len(records):
        blen = (data[pos + 1] << 8) | data[pos + 2]
        if blen <= 3:
            break
        blen = min(blen, len(data) - pos)
        body, used, k = blen - 3, 0, 0
        while used < body and r < len(records):
            out.append((blk, k))
            used += records[r]["len"]
            r += 1
            k += 1
        if used != body:
            return None
        pos += blen
        blk += 1
    return out if r == len(records) else None


def fmt(col, value):
    if value is None:
        return ""
    if col == "mode3a":
        return ("%04o" % value) if isinstance(value, int) else str(value).zfill(4)
    if col == "address":
        return ("%06X" % value) if isinstance(value, int) else str(value).upper().zfill(6)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def record_row(rec):
    fmap = FIELD_MAP.get(rec["category"], DEFAULT_MAP)
    row = {"category": rec["category"]}
    for col, (item, field) in fmap.items():
        try:
            row[col] = fmt(col, rec[item][field]["val"])
        except (KeyError, TypeError):
            row[col] = ""
    return row


def decode(data):
    """asterix.parse on one UDP payload / raw file -> list of (block, rec_idx, rec)."""
    recs = asterix.parse(data, verbose=False)
    idx = block_indices(data, recs)
    if idx is None:
        print("WARNING: record lengths do not match block headers; block index left empty",
              file=sys.stderr)
        idx = [("", "")] * len(recs)
    return [(b, k, rec) for (b, k), rec in zip(idx, recs)]


# --------------------------------------------------------------------------
# summary
# --------------------------------------------------------------------------

class Summary:
    def __init__(self):
        self.packets = 0
        self.skipped = collections.Counter()
        self.payloads = 0
        self.first_seen = {}                        # payload bytes -> packet index
        self.occurrences = collections.defaultdict(list)  # payload -> [(ts, flow)]
        self.by_cat = collections.Counter()
        self.stubs = 0
        self.cat48_all = collections.Counter()
        self.cat48_unique = collections.Counter()
        self.rotation = collections.Counter()
        self.sites = collections.Counter()
        self.flows = collections.Counter()          # (src, sport, dst, dport) -> packets
        self.flow_radars = collections.defaultdict(set)
        self.latency = collections.defaultdict(list)  # (cat, sac, sic) -> ts-of-day - ToD
        self.decode_s = 0.0

    def add_packet(self, idx, ts, payload, info, rows):
        self.packets += 1
        if payload is None:
            self.skipped[info.get("skip", "?")] += 1
            return
        self.payloads += 1
        flow = (info["src"], info["sport"], info["dst"], info["dport"])
        self.flows[flow] += 1
        first = payload not in self.first_seen
        if first:
            self.first_seen[payload] = idx
        self.occurrences[payload].append((ts, flow))
        for row in rows:
            if row["category"] == 48 and row["sac"] != "":
                key = (int(row["sac"]), int(row["sic"]))
                if first:
                    self.cat48_unique[key] += 1
            if row["sac"] != "":
                self.flow_radars[flow].add((row["category"], int(row["sac"]), int(row["sic"])))
                if first and row["tod_s"] != "":
                    self.latency[(row["category"], int(row["sac"]), int(row["sic"]))].append(
                        ts % 86400.0 - float(row["tod_s"]))

    def add_record(self, row, rec):
        self.by_cat[row["category"]] += 1
        if rec.get("hexdata") is None:
            self.stubs += 1
        if row["category"] == 48 and row["sac"] != "":
            self.cat48_all[(int(row["sac"]), int(row["sic"]))] += 1
        if row["category"] == 34 and row["sac"] != "":
            key = (int(row["sac"]), int(row["sic"]))
            if row["rotation_s"] != "":
                self.rotation[key + (row["rotation_s"],)] += 1
            if row["site_lat_deg"] != "":
                self.sites[key + (row["site_height_m"], row["site_lat_deg"],
                                  row["site_lon_deg"])] += 1

    def print(self, is_pcap, out=sys.stdout):
        p = lambda *a: print(*a, file=out)
        total = sum(self.by_cat.values())
        if is_pcap:
            p("packets: %d   UDP payloads: %d   unique payloads (by bytes): %d"
              % (self.packets, self.payloads, len(self.first_seen)))
            for reason, n in sorted(self.skipped.items()):
                p("  skipped (%s): %d" % (reason, n))
            mult = collections.Counter(len(v) for v in self.occurrences.values())
            p("payload multiplicity: " + ", ".join(
                "%dx: %d" % (m, n) for m, n in sorted(mult.items())))
        p("records: %d (%s)%s" % (
            total, ", ".join("CAT%03d: %d" % (c, n) for c, n in sorted(self.by_cat.items())),
            ("   undecodable stub records: %d" % self.stubs) if self.stubs else ""))
        if self.cat48_all:
            p("CAT048 records by SAC/SIC:" + ("  all / unique payloads only" if is_pcap else ""))
            for key in sorted(self.cat48_all):
                if is_pcap:
                    p("  %3d/%-3d  %5d / %5d" % (key + (self.cat48_all[key], self.cat48_unique[key])))
                else:
                    p("  %3d/%-3d  %5d" % (key + (self.cat48_all[key],)))
        p("CAT034 antenna rotation periods (I041):" + ("" if self.rotation else " none"))
        for (sac, sic, rot), n in sorted(self.rotation.items()):
            p("  %3d/%-3d  %s s  (x%d)" % (sac, sic, rot, n))
        p("CAT034 site positions (I120):" + ("" if self.sites else " none"))
        for (sac, sic, h, lat, lon), n in sorted(self.sites.items()):
            p("  %3d/%-3d  height %s m  lat %s  lon %s  (x%d)" % (sac, sic, h, lat, lon, n))
        if is_pcap:
            self._print_lans(p)
        if self.latency:
            p("capture time-of-day minus record ToD (s, unique payloads): median [min, max]")
            for key in sorted(self.latency):
                v = self.latency[key]
                p("  CAT%03d %3d/%-3d  %.3f [%.3f, %.3f]" % (key + (statistics.median(v), min(v), max(v))))
        p("decode time (asterix.parse): %.3f s, %.0f records/s"
          % (self.decode_s, total / self.decode_s if self.decode_s > 0 else float("nan")))

    def _print_lans(self, p):
        p("flows (src:port -> dst:port  packets  radars CAT/SAC/SIC):")
        for flow in sorted(self.flows):
            radars = " ".join("%03d/%d/%d" % r for r in sorted(self.flow_radars[flow]))
            p("  %s:%d -> %s:%d  %4d  %s" % (flow + (self.flows[flow], radars)))
        # pair up copies of the same payload received from different sources
        pairs = collections.defaultdict(list)
        same_src = 0
        for occ in self.occurrences.values():
            if len(occ) < 2:
                continue
            srcs = [f[0] for _, f in occ]
            if len(set(srcs)) < len(srcs):
                same_src += 1
            if len(occ) == 2 and srcs[0] != srcs[1]:
                (t0, f0), (t1, f1) = sorted(occ, key=lambda o: o[1][0])  # order by src IP
                pairs[(f0[0], f1[0])].append((t1 - t0, f0, f1))
        if same_src:
            p("payloads repeated from the same source: %d" % same_src)
        for (a, b), lst in sorted(pairs.items()):
            dts = [x[0] for x in lst]
            p("LAN copies %s vs %s: %d pairs; t(%s) - t(%s): median %.3f ms, min %.3f, max %.3f;"
              " %s first in %d, %s first in %d"
              % (a, b, len(lst), b, a, 1e3 * statistics.median(dts), 1e3 * min(dts),
                 1e3 * max(dts), a, sum(d > 0 for d in dts), b, sum(d < 0 for d in dts)))
            by_flow = collections.defaultdict(list)
            for dt, f0, f1 in lst:
                by_flow[(f0, f1)].append(dt)
            for (f0, f1), v in sorted(by_flow.items()):
                p("  %s:%d -> %s:%d  |  %s:%d -> %s:%d   n=%d  dt median %.3f ms [%.3f, %.3f]"
                  % (f0 + f1 + (len(v), 1e3 * statistics.median(v), 1e3 * min(v), 1e3 * max(v))))


# --------------------------------------------------------------------------

def is_pcap_file(path):
    with open(path, "rb") as f:
        return f.read(4) in (b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\xc3\xd4",
                             b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")


def main(argv=None):
    ap = argparse.ArgumentParser(
        description="Reference-decode an ASTERIX recording (classic .pcap of UDP datagrams, "
                    "or a raw file of concatenated data blocks) with asterix_decoder and write "
                    "one CSV row per record (gzip'd). Column/key mapping: see module docstring.")
    ap.add_argument("input", help="classic pcap file, or raw concatenated ASTERIX data blocks")
    ap.add_argument("output", help="output CSV, gzip-compressed (e.g. out.csv.gz)")
    args = ap.parse_args(argv)

    summary = Summary()
    pcap = is_pcap_file(args.input)
    with open(args.output, "wb") as raw_out:
        gz = gzip.GzipFile(filename="", mode="wb", fileobj=raw_out, mtime=0)
        text = io.TextIOWrapper(gz, encoding="ascii", newline="")
        writer = csv.DictWriter(text, fieldnames=COLUMNS, lineterminator="\n")
        writer.writeheader()

        def emit(pkt, ts_text, decoded):
            rows = []
            for blk, k, rec in decoded:
                row = record_row(rec)
                row.update(packet=pkt, packet_ts=ts_text, block_in_packet=blk, record_in_block=k)
                writer.writerow(row)
                summary.add_record(row, rec)
                rows.append(row)
            return rows

        if pcap:
            for idx, ts_text, ts, payload, info in read_pcap(args.input):
                rows = []
                if payload:
                    t0 = time.perf_counter()
                    decoded = decode(payload)
                    summary.decode_s += time.perf_counter() - t0
                    rows = emit(idx, ts_text, decoded)
                summary.add_packet(idx, ts, payload, info, rows)
        else:
            with open(args.input, "rb") as f:
                data = f.read()
            t0 = time.perf_counter()
            decoded = decode(data)
            summary.decode_s += time.perf_counter() - t0
            emit(0, "", decoded)
        text.close()
    sys.stdout.flush()
    summary.print(pcap)


if __name__ == "__main__":
    main()
