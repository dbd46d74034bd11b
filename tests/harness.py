"""Multi-process test harness: real router, real services as separate processes.

The process manager itself is ``tools/rigctl.py`` (shared with the demo and the trial
runner); this module gives tests its names and the small waiting helpers.
"""

from __future__ import annotations

from tools.rigctl import (  # noqa: F401 - re-exported for tests
    REPO,
    LoopbackRig,
    Proc,
    free_port,
    get_queue,
    wait_for,
    wait_port,
)

RigProcesses = LoopbackRig
