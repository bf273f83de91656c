#!/usr/bin/env python3
"""Independent decoding of a CAT063 file with asterix_decoder (PyPI asterix_decoder==0.7.11, the
C++ decoder of Croatia Control, its asterix_cat063_1_3.xml). Nothing is imported from this
repository. Prints one JSON object per record: I010, I030, I050, I070, I080, I081, I090, I091,
I092 as the decoder scales them (field -> value). Run it in a separate environment:

    python3 -m venv /tmp/astx && /tmp/astx/bin/pip install asterix_decoder==0.7.11
    /tmp/astx/bin/python jobs/cat063_decode.py FILE.c063
"""

import json
import sys

import asterix

ITEMS = ("I010", "I030", "I050", "I060", "I070", "I080", "I081", "I090", "I091", "I092")

with open(sys.argv[1], "rb") as fh:
    records = asterix.parse(fh.read())
out = []
for rec in records:
    row = {"category": rec["category"]}
    for item in ITEMS:
        if item in rec:
            row[item] = {field: value["val"] for field, value in rec[item].items() if isinstance(value, dict) and "val" in value}
    out.append(row)
json.dump(out, sys.stdout)
