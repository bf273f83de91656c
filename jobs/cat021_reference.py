#!/usr/bin/env python3
"""CAT021 (ADS-B) reference decodings by asterix_decoder, and our own file to the layout of the real
``cat21_re.ast``.

The real ``install/sample_data/cat21_re.ast`` of CroatiaControlLtd/asterix (two CAT021 edition 2.x
blocks of one record each, with a Reserved Expansion field) is not in asterix_decoder's source
package on PyPI (its MANIFEST.in takes only ``*.raw`` and ``*.pcap`` from install/sample_data, in
every release), so the test suite, which reaches PyPI only, cannot get it. This script writes a file
of our own to exactly its layout (the same items, I021/010, /040 with its extension, /130, /080,
/073, /074, /090, /210, /020, /016, /132, the compound /295 and the RE field, in two blocks) with
values of our own, and dumps what asterix_decoder decodes from a CAT021 file, field by field, as
JSON, so that ``tests/formats/test_adsb.py`` can compare our decoder with it:

    python3 jobs/cat021_reference.py layout tests/fixtures/asterix/cat021_re_layout.ast
    /path/to/astx-venv/bin/python jobs/cat021_reference.py dump tests/fixtures/asterix/cat021_re_layout.ast \
        tests/fixtures/asterix/cat021_re_layout_reference.json
    /path/to/astx-venv/bin/python jobs/cat021_reference.py dump cat21_re.ast tests/fixtures/asterix/cat21_re_reference.json

``dump`` needs ``asterix_decoder==0.7.11`` (``pip install asterix_decoder==0.7.11`` in a venv of its
own; nothing of this repository is imported). Per record it writes (asterix_decoder's keys):
sac, sic (I010 SAC, SIC); tod_s (I071 time_of_applicability_position, else I073
time_reception_position); lat_deg, lon_deg (I131, else I130 Lat, Lon); address (I080 TAddr);
fl (I145 FL); geometric_height_ft (I140 GH); nucp_nic (I090 NUCp_or_NIC); nacp (I090 NACp);
sil (I090 SIL); ground (I040 GBS); and the record's length.
"""

import json
import struct
import sys


def _item_130(lat_deg, lon_deg):
    """I021/130 of edition 2.x: 2 x 3 bytes, 180 / 2^23 deg."""
    def three(v):
        return (round(v / 180 * 2**23) & 0xFFFFFF).to_bytes(3, "big")
    return three(lat_deg) + three(lon_deg)


def layout_record(sac, sic, ground, lat_deg, lon_deg, address, tod_s, fraction_s, nic, ecat, period_s, amplitude_dbm,
                  ages_s, re_bytes):
    """One record with cat21_re.ast's FSPEC (FRN 1, 2, 6, 11, 12, 13, 17, 18, 30, 35, 38, 42, 48)."""
    fspec = bytes([0xC5, 0x1D, 0x31, 0x01, 0x43, 0x23, 0x04])
    items = [
        bytes([sac, sic]),                                              # I021/010
        bytes([0x01, 0x40 if ground else 0x00]),                        # I021/040, first extension: GBS
        _item_130(lat_deg, lon_deg),                                    # I021/130
        address.to_bytes(3, "big"),                                     # I021/080
        (round(tod_s * 128) % (86400 * 128)).to_bytes(3, "big"),        # I021/073
        (round(fraction_s * 2**30) & 0x3FFFFFFF).to_bytes(4, "big"),    # I021/074 (FSI 0)
        bytes([(nic & 15) << 1]),                                       # I021/090: NUCr 0, NIC, no extension
        bytes([0x12]),                                                  # I021/210: VN 2 (DO-260B), LTT 2 (1090 ES)
        bytes([ecat]),                                                  # I021/020
        bytes([round(period_s * 2)]),                                   # I021/016 (1/2 s)
        struct.pack(">b", amplitude_dbm),                               # I021/132
        bytes([0x54]) + bytes(round(a * 10) for a in ages_s),          # I021/295: subfields 2, 4, 6 (1/10 s)
        bytes([len(re_bytes) + 1]) + re_bytes,                          # RE
    ]
    return fspec + b"".join(items)


def layout_file():
    """Two blocks of one record each, values of our own."""
    records = [
        layout_record(12, 34, False, 45.81234, 15.98765, 0x3C6586, 43200.25, 0.2471, 7, 3, 1.0, -71, (0.5, 1.0, 2.0),
                      bytes([0x08, 0xE0, 0x02, 0x11])),
        layout_record(12, 34, True, -33.9501, -7.50012, 0x4840D6, 43201.5078125, 0.5039, 0, 20, 2.5, -90, (0.0, 0.7, 25.0),
                      bytes([0x08, 0xF2, 0x01, 0x40])),
    ]
    return b"".join(bytes([21]) + (len(r) + 3).to_bytes(2, "big") + r for r in records)


def _val(rec, item, field):
    try:
        return rec[item][field]["val"]
    except (KeyError, TypeError):
        return None


def dump(data):
    """asterix_decoder's decoding of a CAT021 file: one dict per record."""
    import asterix

    out = []
    for rec in asterix.parse(data, verbose=False):
        tod = _val(rec, "I071", "time_of_applicability_position")
        if tod is None:
            tod = _val(rec, "I073", "time_reception_position")
        lat, lon = _val(rec, "I131", "Lat"), _val(rec, "I131", "Lon")
        if lat is None:
            lat, lon = _val(rec, "I130", "Lat"), _val(rec, "I130", "Lon")
        address = _val(rec, "I080", "TAddr")
        out.append({
            "category": rec["category"], "length": rec["len"],
            "sac": _val(rec, "I010", "SAC"), "sic": _val(rec, "I010", "SIC"), "tod_s": tod, "lat_deg": lat, "lon_deg": lon,
            "address": None if address is None else int(str(address), 16) if isinstance(address, str) else int(address),
            "fl": _val(rec, "I145", "FL"), "geometric_height_ft": _val(rec, "I140", "GH"),
            "nucp_nic": _val(rec, "I090", "NUCp_or_NIC"), "nacp": _val(rec, "I090", "NACp"), "sil": _val(rec, "I090", "SIL"),
            "ground": _val(rec, "I040", "GBS"),
        })
    return out


def main(argv):
    if len(argv) == 2 and argv[0] == "layout":
        with open(argv[1], "wb") as fh:
            fh.write(layout_file())
        return 0
    if len(argv) == 3 and argv[0] == "dump":
        with open(argv[1], "rb") as fh:
            records = dump(fh.read())
        with open(argv[2], "w") as fh:
            json.dump({"decoder": "asterix_decoder 0.7.11", "records": records}, fh, indent=1)
            fh.write("\n")
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
