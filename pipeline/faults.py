"""Named points where a test harness can kill the process (``RADAR_BIAS_KILL_AT=name``).

Used by the tests that prove a run killed at any of these points leaves nothing
partial visible and that the next run completes. Unset, a checkpoint does nothing.
"""

from __future__ import annotations

import os
import signal


def checkpoint(name: str) -> None:
    if os.environ.get("RADAR_BIAS_KILL_AT") == name:
        os.kill(os.getpid(), signal.SIGKILL)
