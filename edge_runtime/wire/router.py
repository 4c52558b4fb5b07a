"""`edge-observer router`: a zenoh router, where sensors, consumers and daemons meet.

Peers do not relay between other peers; a router does.  It is a zenoh session opened in
router mode (zenoh's own routing), loopback by default with multicast scouting off, and it
exits 0 on SIGTERM or SIGINT.
"""
from __future__ import annotations

import logging
import signal
import threading

from edge_runtime.wire.zenoh_transport import build_config, open_session

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
log = logging.getLogger("edge-observer")


def run_router(config_file: str | None, listen: list[str], connect: list[str]) -> int:
    conf = build_config(config_file, listen or ([] if config_file else [DEFAULT_LISTEN]), connect, "router")
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    session = open_session(conf)
    try:
        log.info("zenoh router %s listening on %s", session.zid(), ", ".join(listen or [DEFAULT_LISTEN]))
        while not done.wait(0.2):
            pass
    finally:
        session.close()
    log.info("router stopped")
    return 0
