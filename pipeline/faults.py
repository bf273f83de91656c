"""Named points where a test harness can kill the process (``RADAR_BIAS_KILL_AT=name``).

Used by the tests that prove a run killed at any of these points leaves nothing
partial visible and that the next run completes. With ``RADAR_BIAS_KILL_ONCE=path``
only the first process to reach the point dies (it creates ``path`` first): how a
test kills one Dask worker in the middle of an estimate and lets the retry live.
Unset, a checkpoint does nothing.
"""

from __future__ import annotations

import os
import signal


def checkpoint(name: str) -> None:
    """A named kill point: when RADAR_BIAS_KILL_AT names it, the process kills itself here
    (SIGKILL), for the tests of atomic visibility."""
    if os.environ.get("RADAR_BIAS_KILL_AT") != name:
        return
    once = os.environ.get("RADAR_BIAS_KILL_ONCE")
    if once:
        try:
            os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
    os.kill(os.getpid(), signal.SIGKILL)
