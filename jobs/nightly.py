"""The nightly job, for a scheduler: the same as `radar-bias nightly`, with its exit codes.

    python jobs/nightly.py --archive /data/archive --radars /data/sites.toml --warehouse /data/wh
"""

import sys

from pipeline.cli import main

if __name__ == "__main__":
    sys.exit(main(["nightly", *sys.argv[1:]]))
