"""How the suite shares a 2-core machine when it runs on two pytest-xdist workers.

``tools/test.sh`` runs ``pytest -n 2 --dist loadgroup``. Each test module is one work unit
(its module-scoped fixtures, often a rig of processes, start once), except:

- ``RIG`` modules start a whole simulated rig that traps a particle (simulator rendering two
  cameras, every service, the emulated CAN bus: about one core). They form one group, so at
  most one of them runs at a time, beside the other worker's lighter tests; they are put first
  so that this long group starts at once and the other worker fills the time around it.
- the cross-checks against levitate and osaft share one reference venv that the first of them
  builds (``tests/reference_venv.py``): one group, so two workers never build it at once.

Without xdist (``pytest tests/...``, ``-p no:xdist``) the marks do nothing and the order is
only changed so that rig tests come first.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

#: modules whose tests trap particles in a whole simulated rig (slowest first)
RIG = (
    "test_failover", "test_readme_demo", "test_move_trials", "test_end_to_end",
    "test_locator_calibration_loop", "test_rig_bringup", "test_locator_loop", "test_ctl",
    "test_multihost", "test_ctl_multihost", "test_failover_can", "test_controller_trials",
    "test_observability_replay",
)
REFERENCE_VENV = ("test_acoustics_partialwave_levitate", "test_acoustics_partialwave_osaft")


def _group(item: pytest.Item) -> str:
    module = Path(str(item.fspath)).stem
    if module in RIG:
        return "rig"
    if module in REFERENCE_VENV:
        return "reference-venv"
    return module


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    rank = {name: i for i, name in enumerate(RIG)}
    # stable sort: the rig group first (slowest module first), the rest in collection order
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).stem, len(RIG)))


def pytest_configure(config: pytest.Config) -> None:
    """Rest tables that services compute go to a cache dir of this run, not the user's
    (``common.acoustics.rest.default_cache_file``; the services the tests start inherit it)."""
    os.environ.setdefault("ACOUSTRAP_CACHE_DIR", tempfile.mkdtemp(prefix="acoustrap-cache-"))
