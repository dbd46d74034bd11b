"""Tighter timer slack for threads that must wake at a given moment (Linux).

Linux lets a sleeping thread's timed wake-up (``select``/``poll`` timeouts, ``time.sleep``)
fire up to its *timer slack* late, 50 µs by default, so that wake-ups can be coalesced. The
FPGA emulator releases each frame at the moment the wire would deliver it; on this VM its
``select`` timeouts fired 95 µs late (median) with the default slack and 46 µs with 1 µs.
``prctl(PR_SET_TIMERSLACK)`` sets it for the calling thread only.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

PR_SET_TIMERSLACK = 29  # <linux/prctl.h>


def tighten_timer_slack(slack_ns: int = 1000) -> bool:
    """Set the calling thread's timer slack to ``slack_ns`` (ns); True if the kernel took it
    (False on other systems or when prctl fails: timing is then only less precise)."""
    if not sys.platform.startswith("linux"):
        return False
    if slack_ns <= 0:
        raise ValueError(f"slack_ns = {slack_ns!r}: must be positive (0 restores the default)")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
