"""The trapping controller (the paper's Fig. 9): operator-chosen material, three consecutive
stereo detections, trap placement by a strategy, confirmation that the particle is held,
retries, and a safe state when a service it depends on disappears.

``machine.py`` holds the state machine (no Zenoh, fed with messages and a clock),
``strategy.py`` the trap placement strategies, ``config.py`` the options, and
``__main__.py`` the service that wires them to Zenoh on the shared runtime.
"""
