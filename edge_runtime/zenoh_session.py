"""Zenoh configuration from the command line, safe by default.

Defaults: multicast scouting off and listening nowhere unless -l says where (this runtime
never binds all interfaces on its own).  A user's JSON5 file (-c) is applied as given, so
routers, TLS and access control work as zenoh documents them; -l/-e/-m then override.
"""
from __future__ import annotations

import json
import time


class ConfigError(ValueError):
    pass


def build_config(config_file: str | None = None, listen=(), connect=(), mode: str | None = None):
    import zenoh

    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as e:  # noqa: BLE001 - zenoh raises ZError for parse problems
        raise ConfigError(f"{config_file}: not a usable zenoh config ({str(e).splitlines()[0][:160]})") from None
    try:
        if not config_file:
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        elif listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"bad zenoh endpoint or mode ({str(e).splitlines()[0][:160]})") from None
    return conf


def lease_seconds(conf) -> float:
    """The session's transport lease (`transport/link/tx/lease`, ms): how long the others
    keep this session's declarations (liveliness tokens) after it stops answering."""
    try:
        return float(json.loads(conf.get_json("transport/link/tx/lease"))) / 1000.0
    except Exception:  # noqa: BLE001 - a zenoh without the key: its documented default
        return 10.0


def open_client(endpoint: str, timeout: float = 20.0):
    """A client session of the zenoh node listening on `endpoint`, retried until it is up
    (a process just started) or `timeout` seconds have passed (ConfigError then)."""
    import zenoh

    deadline = time.time() + timeout
    while True:
        try:
            return zenoh.open(build_config(None, [], [endpoint], "client"))
        except zenoh.ZError:
            if time.time() > deadline:
                raise ConfigError(f"nothing answers on {endpoint}") from None
            time.sleep(0.05)


def open_session(conf):
    import zenoh

    try:
        return zenoh.open(conf)
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"cannot open the zenoh session ({str(e).splitlines()[0][:160]})") from None
