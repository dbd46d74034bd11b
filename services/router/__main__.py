"""``python -m services.router``: Python zenoh in router mode, gossip on, admin space on,
loopback by default (``deploy/zenoh/router.json5``; ``--listen tcp/127.0.0.1:PORT`` moves it).

The router is a Service like the others, so it too has a liveliness token and answers
status queries; its session is the router itself.
"""

from __future__ import annotations

import sys

from common.runtime import Service
from common.zsession import ROUTER_CONFIG


class Router(Service):
    """The Zenoh router of one rig."""

    NAME = "router"
    ZENOH_CONFIG = ROUTER_CONFIG
    ZENOH_MODE = "router"

    def details(self) -> dict:
        info = self.session.info
        return {
            "zid": str(info.zid()),
            "routers": [str(z) for z in info.routers_zid()],
            "peers": [str(z) for z in info.peers_zid()],
        }


if __name__ == "__main__":
    sys.exit(Router.main())
