"""The runtime's log lines: `--log-format text` (the default, for a terminal) or `json`
(one JSON object a line, for journald or a log shipper).

A JSON line has `time` (ISO 8601, UTC), `level`, `logger`, `event`, `message`, and, where the
call site gave them, `plant` and `counters`.  `event` is a stable name a shipper can match
on (`plant_counters`, `frame_refused`, `plant_new`, `fallback`, ...): a call site names it
with `extra={"event": ...}`; a line without one gets `log`.  Call sites pass the fields with
`fields(event, plant=..., counters=...)`.
"""
from __future__ import annotations

import datetime
import json
import logging
import sys

FORMATS = ("text", "json")
TEXT_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def fields(event: str, plant: str | None = None, counters: dict | None = None) -> dict:
    """The `extra=` of a log call: the structured fields of a JSON line."""
    out = {"event": event}
    if plant is not None:
        out["plant"] = plant
    if counters is not None:
        out["counters"] = counters
    return out


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = {"time": datetime.datetime.fromtimestamp(record.created, datetime.timezone.utc)
                .isoformat(timespec="milliseconds"),
                "level": record.levelname.lower(), "logger": record.name,
                "event": getattr(record, "event", "log"), "message": record.getMessage()}
        for key in ("plant", "counters"):
            if hasattr(record, key):
                line[key] = getattr(record, key)
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def setup(fmt: str = "text", level: int = logging.INFO) -> None:
    """The root logger's one handler, on stderr (journald takes stderr under systemd)."""
    if fmt not in FORMATS:
        raise ValueError(f"--log-format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    handler.edge_observer = True  # replaced by the next setup; other handlers (a test's capture) stay
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "edge_observer", False)]:
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
