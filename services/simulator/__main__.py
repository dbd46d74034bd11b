"""``python -m services.simulator``: the digital twin (see :mod:`services.simulator.service`)."""

from services.simulator.service import SimulatorService

raise SystemExit(SimulatorService.main())
