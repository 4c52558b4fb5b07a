"""`edge-observer acl`: the daemon's access-control configuration, with one credential per
sensor that may put only its own plants' keys (issue 34: under one shared sensor credential,
any sensor could feed, reset or re-parameterise every plant).

    edge-observer acl --sensor sensor=a --sensor sensor-b=b,c [--prefix P] [-l tcp/127.0.0.1:7447]

prints a zenoh configuration (JSON5: JSON with comments) for `edge-observer run -c FILE`:
user/password authentication, `access_control` with default deny, and for each sensor user a
subject whose rules name its plants' keys (`<prefix>/<plant>/{y,reset,truth,coeffs}` in, and
its plants' `u` out with `--control`).  Consumers (user `consumer`) subscribe to estimates and
monitor frames and query the status (`<prefix>/@status/*` and the documented wildcard
`<prefix>/@status/**`); operators (user `admin`) also put model swaps.  The shipped
`configs/daemon-acl.json5` is this command's output for `--sensor sensor=a --sensor sensor-b=b`
(a test says so).  Passwords are not in the file: the daemon reads `credentials.txt`.
"""
from __future__ import annotations

import json

from edge_runtime.wire.keys import check_id, check_prefix

SENSOR_SUFFIXES = ("y", "reset", "truth", "coeffs")

HEADER = """\
// The daemon as the hub of a closed deployment: user/password authentication and zenoh's
// own access control, one credential per sensor.  Use:  edge-observer run --model M -c FILE
// Made by:  edge-observer acl {args}
// Each sensor user may only put its own plants' measurements, resets, true states and
// coefficients, and receive their inputs (U, with --control): one sensor's credential
// cannot feed or reset another plant.  Consumers (user "consumer") may only subscribe to
// estimates and monitor frames, query the status (<prefix>/@status/* and @status/**) and
// watch the daemons' liveliness; operators (user "admin") may also put a model swap on
// <prefix>/@admin/*/model (with --model-dir); nobody but the daemon itself puts on
// <prefix>/*/estimate or <prefix>/*/u.  Default: deny.  A new plant is a new sensor entry:
// run the command again with it (docs/install.md, "Access control and TLS").
// Credentials are NOT in this file: write credentials.txt (one "user:password" per line)
// beside the daemon's working directory.
"""


def parse_sensor(text: str) -> tuple[str, list[str]]:
    """`USER=PLANT[,PLANT...]` -> (user, plants); ValueError naming what is wrong."""
    user, sep, plants = text.partition("=")
    if not sep or not user or not plants:
        raise ValueError(f"--sensor {text!r}: expected USER=PLANT[,PLANT...]")
    if not user.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"--sensor {text!r}: a user name is letters, digits, - and _")
    return user, [check_id(p, "--sensor plant id") for p in plants.split(",")]


def daemon_acl(prefix: str, sensors: dict[str, list[str]], listen: str = "tcp/127.0.0.1:7447") -> dict:
    """The configuration as a dict (what `render` writes)."""
    check_prefix(prefix)
    if not sensors:
        raise ValueError("at least one --sensor USER=PLANT is needed")
    p = prefix
    rules = []
    subjects = []
    policies = []
    for i, (user, plants) in enumerate(sensors.items()):
        own = [f"{p}/{plant}/{s}" for plant in plants for s in SENSOR_SUFFIXES]
        rules += [
            {"id": f"sensor {user} puts", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": own},
            {"id": f"sensor {user} control subscriptions", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber"], "key_exprs": [f"{p}/{plant}/u" for plant in plants]},
            {"id": f"sensor {user} control out", "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": [f"{p}/{plant}/u" for plant in plants]},
        ]
        subjects.append({"id": f"sensor {user}", "usernames": [user]})
        policies.append({"subjects": [f"sensor {user}"],
                         "rules": [f"sensor {user} puts", "daemon subscriptions out", f"sensor {user} control subscriptions",
                                   f"sensor {user} control out"]})
    status = [f"{p}/@status/*", f"{p}/@status/**"]
    rules += [
        # lets a sensor see that the daemon subscribes (replay --wait uses the matching status)
        {"id": "daemon subscriptions out", "permission": "allow", "flows": ["egress"], "messages": ["declare_subscriber"],
         "key_exprs": [f"{p}/*/{s}" for s in SENSOR_SUFFIXES]},
        {"id": "estimate subscriptions in", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": [f"{p}/*/estimate", f"{p}/*/monitor"]},
        {"id": "estimates out", "permission": "allow", "flows": ["egress"], "messages": ["put"],
         "key_exprs": [f"{p}/*/estimate", f"{p}/*/monitor"]},
        {"id": "status queries in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": status},
        {"id": "status out", "permission": "allow", "flows": ["egress"], "messages": ["declare_queryable", "reply"],
         "key_exprs": status},
        {"id": "admin commands in", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [f"{p}/@admin/*/model"]},
        {"id": "liveliness", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{p}/@alive/*"]},
    ]
    subjects += [{"id": "consumers", "usernames": ["consumer"]}, {"id": "admins", "usernames": ["admin"]}]
    policies += [
        {"subjects": ["consumers"], "rules": ["estimate subscriptions in", "estimates out", "status queries in",
                                              "status out", "liveliness"]},
        {"subjects": ["admins"], "rules": ["admin commands in", "estimate subscriptions in", "estimates out",
                                           "status queries in", "status out", "liveliness"]},
    ]
    return {
        "mode": "peer",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "daemon", "password": "change-me-daemon",
                                          "dictionary_file": "credentials.txt"}}},
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                           "policies": policies},
    }


def render(prefix: str, sensors: dict[str, list[str]], listen: str = "tcp/127.0.0.1:7447", args: str = "") -> str:
    """The file's text: the header (with the command that made it), then the JSON."""
    return HEADER.format(args=args) + json.dumps(daemon_acl(prefix, sensors, listen), indent=2) + "\n"
