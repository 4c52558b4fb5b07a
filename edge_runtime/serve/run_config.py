"""`edge-observer run --config daemon.toml`: the daemon's flags as a TOML file.

One key per `run` flag, named as the flag with dashes as underscores (`--max-plants` is
`max_plants`, `-c/--zenoh-config` is `zenoh_config`); a repeatable flag takes a list.  The
argparse parser of `run` is the one definition of the keys, their types and their ranges:
a file's value goes through the flag's own type check, so the file and the command line
refuse the same values.  Precedence: defaults < file < flags given on the command line (a
repeatable flag given on the command line replaces the file's list).  Relative paths in a
file (`zenoh_config`, `rerun_save`, `model_dir`, `record_fallbacks`, a `model` ending in
`.onnx`) are relative to the file's
folder, so `/etc/edge-observer/a.toml` may name `zenoh_config = "zenoh.json5"`.

`to_toml` writes the effective configuration back (`--print-config`): every key, the unset
ones as comments, in the parser's order; the output is a valid file that loads to the same
configuration.  tomllib reads; the writer is a dozen lines here because the values are flat
scalars and lists of strings, and a library writer (tomli-w) cannot write the comments.
"""
from __future__ import annotations

import argparse
import json
import os
import tomllib
from pathlib import Path

NOT_KEYS = {"help", "config", "print_config"}  # flags about the file itself, not keys in it
PATH_KEYS = ("zenoh_config", "rerun_save", "model_dir", "record_fallbacks")
# what the daemon writes: a relative path goes under the service's state directory when systemd
# gives one ($STATE_DIRECTORY, the unit's StateDirectory=: the one writable folder under
# ProtectSystem=strict), else beside the file like the others
OUTPUT_KEYS = ("rerun_save", "record_fallbacks")


class ConfigFileError(ValueError):
    """A config file that cannot be used: one line naming the file and the key."""


def keys(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """dest -> action of every flag a config file may set, in the parser's order."""
    return {a.dest: a for a in parser._actions if a.dest not in NOT_KEYS and a.option_strings}


def _kind(action: argparse.Action) -> str:
    if action.nargs == 0:
        return "bool"
    return "list" if isinstance(action, argparse._AppendAction) else "scalar"


def _base(action: argparse.Action) -> str:
    """What one value of the flag is: int, float or str (the numeric types name themselves)."""
    name = getattr(action.type, "__name__", "str")
    return name if name in ("int", "float") else "str"


def _check(path: str, key: str, action: argparse.Action, value):
    """One key's value, converted and checked as its flag's would be."""
    kind = _kind(action)

    def refuse(why):
        raise ConfigFileError(f"{path}: key {key!r}: {why}")

    if kind == "bool":
        if not isinstance(value, bool):
            refuse(f"must be true or false, got {value!r}")
        return value
    items = value if kind == "list" else [value]
    if kind == "list" and not isinstance(value, list):
        refuse(f"must be a list (a repeatable flag), got {value!r}")
    out, base = [], _base(action)
    for v in items:
        if base == "int" and (isinstance(v, bool) or not isinstance(v, int)):
            refuse(f"must be a whole number, got {v!r}")
        if base == "float" and (isinstance(v, bool) or not isinstance(v, (int, float))):
            refuse(f"must be a number, got {v!r}")
        if base == "str" and not isinstance(v, str):
            refuse(f"must be a string, got {v!r}")
        if action.type is not None:
            try:
                v = action.type(v if isinstance(v, str) else repr(v))
            except argparse.ArgumentTypeError as e:
                refuse(str(e))
            except ValueError:  # repr of a whole number past Python's digit limit (4,300 digits)
                refuse("a number far out of range")
        if action.choices is not None and v not in action.choices:
            refuse(f"must be one of {', '.join(map(str, action.choices))}, got {v!r}")
        out.append(v)
    return out if kind == "list" else out[0]


def load(path: str, parser: argparse.ArgumentParser) -> dict:
    """The file's keys, checked: {dest: value}.  ConfigFileError names the file and the key."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigFileError(f"--config {path}: no such file") from None
    except IsADirectoryError:
        raise ConfigFileError(f"--config {path}: is a folder, not a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigFileError(f"{path}: not valid TOML ({str(e).splitlines()[0]})") from None
    except RecursionError:  # tomllib recurses per level of nesting
        raise ConfigFileError(f"{path}: nested too deeply to read (the keys are flat, one per flag)") from None
    except (ValueError, OSError) as e:  # e.g. a number past Python's digit limit, an unreadable file
        raise ConfigFileError(f"{path}: cannot be read as a config file ({str(e).splitlines()[0][:160]})") from None
    known = keys(parser)
    values = {}
    for key, value in raw.items():
        if key not in known:
            hint = " (a table: the keys are flat, one per flag)" if isinstance(value, dict) else ""
            raise ConfigFileError(f"{path}: unknown key {key!r}{hint}; the keys are `edge-observer run`'s flags "
                                  f"with - as _ (see edge_runtime/configs/daemon.example.toml)")
        values[key] = _check(path, key, known[key], value)
    here = p.resolve().parent
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]  # (systemd lists several with ':')
    for key in PATH_KEYS:
        if isinstance(values.get(key), str):
            base = Path(state) if key in OUTPUT_KEYS and state else here
            values[key] = str(base / values[key])
    if isinstance(values.get("model"), str) and values["model"].endswith(".onnx"):
        values["model"] = str(here / values["model"])
    return values


def given(parser: argparse.ArgumentParser, tokens: list[str]) -> dict:
    """The dests the command line itself set (no defaults)."""
    saved = [(a, a.default) for a in parser._actions]
    try:
        for a, _ in saved:
            a.default = argparse.SUPPRESS
        return vars(parser.parse_args(tokens))
    finally:
        for a, d in saved:
            a.default = d


def merge(parser: argparse.ArgumentParser, args: argparse.Namespace, tokens: list[str]) -> argparse.Namespace:
    """defaults < the --config file < the flags on the command line."""
    if not getattr(args, "config", None):
        return args
    values = load(args.config, parser)
    values.update(given(parser, tokens))
    merged = vars(parser.parse_args([]))
    merged.update(values)
    merged.update({k: getattr(args, k) for k in ("command", "config", "print_config") if hasattr(args, k)})
    return argparse.Namespace(**merged)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))  # JSON's escapes are a subset of TOML's basic-string escapes


def to_toml(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    lines = ["# edge-observer run: effective configuration (defaults < --config file < flags)"]
    for dest, action in keys(parser).items():
        v = getattr(args, dest, None)
        if v is None:
            lines.append(f"# {dest} =   (unset: {_unset(action)})")
        else:
            lines.append(f"{dest} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def _unset(action: argparse.Action) -> str:
    text = " ".join((action.help or "").split())
    start = text.find("(default")
    return text[start + 1:text.index(")", start)] if start >= 0 and ")" in text[start:] else "not given"
