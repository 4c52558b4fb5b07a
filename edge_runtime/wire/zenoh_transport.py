"""The zenoh transport: configuration from the command line (safe by default) and
`ZenohTransport`, the `edge_runtime.wire.transport.Transport` over a zenoh session.  The only
runtime module besides the router that imports zenoh.

Defaults: multicast scouting off and listening nowhere unless -l says where (this runtime
never binds all interfaces on its own).  A user's JSON5 file (-c) is applied as given, so
routers, TLS and access control work as zenoh documents them; -l/-e/-m then override.
"""
from __future__ import annotations

import json
import logging
import time

from edge_runtime.wire.transport import call_safely

log = logging.getLogger("edge-observer")


class ConfigError(ValueError):
    pass


def build_config(config_file: str | None = None, listen=(), connect=(), mode: str | None = None):
    import zenoh  # here and below: the in-process harnesses and `--help` never load zenoh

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


def config_value(conf, key: str, default):
    """A zenoh config value (`key` as zenoh's path, e.g. `listen/endpoints`), or `default`
    where the config lacks it or leaves it unset (null: zenoh's own default applies)."""
    try:
        value = json.loads(conf.get_json(key))
    except Exception:  # noqa: BLE001 - zenoh raises its own error for a key it does not have
        return default
    return default if value is None else value


def lease_seconds(conf) -> float:
    """The session's transport lease (`transport/link/tx/lease`, ms): how long the others
    keep this session's declarations (liveliness tokens) after it stops answering (zenoh's
    documented default, 10 s, without the key)."""
    return float(config_value(conf, "transport/link/tx/lease", 10_000)) / 1000.0


def open_client(endpoint: str, timeout: float = 20.0) -> "ZenohTransport":
    """A client of the zenoh node listening on `endpoint`, retried until it is up (a process
    just started) or `timeout` seconds have passed (ConfigError then)."""
    import zenoh  # (see build_config)

    deadline = time.time() + timeout
    while True:
        try:
            return ZenohTransport(zenoh.open(build_config(None, [], [endpoint], "client")))
        except zenoh.ZError:
            if time.time() > deadline:
                raise ConfigError(f"nothing answers on {endpoint}") from None
            time.sleep(0.05)


def open_session(conf):
    """A raw zenoh session (the router's)."""
    import zenoh  # (see build_config)

    try:
        return zenoh.open(conf)
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"cannot open the zenoh session ({str(e).splitlines()[0][:160]})") from None


def open_transport(conf) -> "ZenohTransport":
    return ZenohTransport(open_session(conf))


class ZenohTransport:
    """`Transport` over one zenoh session (sessions as context managers: `with` closes it).
    Subscriber and liveliness callbacks run on zenoh's threads."""

    def __init__(self, session):
        import zenoh  # (see build_config)

        self.session, self._put_kind = session, zenoh.SampleKind.PUT
        self._encodings: dict = {}  # media type -> zenoh.Encoding, made once
        self._encoding = zenoh.Encoding

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()

    def subscribe(self, key_expr, handler):
        def on_sample(s):  # every sample of a fleet passes here: one Python frame, no more
            try:
                handler(str(s.key_expr), s.payload.to_bytes())
            except Exception:
                log.exception("transport callback failed")

        return self.session.declare_subscriber(key_expr, on_sample)

    def watch(self, key_expr, handler):
        put = self._put_kind
        return self.session.liveliness().declare_subscriber(
            key_expr, lambda s: call_safely(handler, str(s.key_expr), s.kind == put), history=True)

    def put(self, key, payload, encoding=None):
        if encoding is None:
            self.session.put(key, payload)
            return
        enc = self._encodings.get(encoding)
        if enc is None:
            enc = self._encodings[encoding] = self._encoding(encoding)
        self.session.put(key, payload, encoding=enc)

    def serve(self, key, reply, encoding=None):
        # the reply goes out on this queryable's own key: a wildcard query of several
        # daemons then gets one reply per daemon (zenoh consolidates replies per key)
        kw = {"encoding": encoding} if encoding else {}
        return self.session.declare_queryable(key, lambda q: call_safely(lambda: q.reply(key, reply(), **kw)))

    def declare_token(self, key):
        return self.session.liveliness().declare_token(key)

    def token_exists(self, key, timeout=1.0):
        return any(r.ok is not None for r in self.session.liveliness().get(key, timeout=timeout))

    def get(self, key_expr, timeout=2.0):
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in self.session.get(key_expr, timeout=timeout)
                if r.ok is not None]

    def wait_matched(self, key, timeout):
        pub = self.session.declare_publisher(key)
        try:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if pub.matching_status.matching:
                    return True
                time.sleep(0.01)
            return False
        finally:
            pub.undeclare()

    def close(self):
        self.session.close()
