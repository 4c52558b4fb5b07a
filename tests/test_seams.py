"""The runtime's seams, each on its own: the in-memory transport (zenoh's key-expression
rules, tokens, queryables), a sink added without touching the daemon, a model swap between
two worker rounds, and the import graph (no circle, no torch)."""
import ast
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.errors import rel_l2_global
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from edge_runtime.core.slot import ModelSlot
from edge_runtime.testing.memory_bus import MemoryBus, intersects


@pytest.mark.parametrize("a, b, want", [("p/*/y", "p/a/y", True), ("p/*/y", "p/@status/y", False),
                                        ("p/*/y", "p/a/b/y", False), ("p/**", "p/a/b", True), ("p/**", "p", True),
                                        ("p/*/y", "p/**/y", True), ("p/f$*-5/e", "p/f3-5/e", True),
                                        ("p/f$*-5/e", "p/g3-5/e", False), ("**", "p/@status/x", False),
                                        ("p/@status/**", "p/@status/x", True), ("p/a/y", "p/b/y", False)])
def test_key_expressions_intersect_as_zenoh_says(a, b, want):
    assert intersects(a, b) is want and intersects(b, a) is want


def test_the_memory_bus_delivers_puts_tokens_and_queries_between_sessions():
    bus = MemoryBus()
    one, two = bus.session(), bus.session()
    got, members = [], []
    one.subscribe("p/*/y", lambda k, v: got.append((k, v)))
    two.put("p/a/y", b"1")
    two.put("p/a/estimate", b"2")  # nobody listens there
    assert got == [("p/a/y", b"1")]
    token = two.declare_token("p/@cluster/x")
    one.watch("p/@cluster/*", lambda k, alive: members.append((k, alive)))  # the present ones first
    token.undeclare()
    assert members == [("p/@cluster/x", True), ("p/@cluster/x", False)]
    one.serve("p/@status/d1", lambda: b"one")
    two.serve("p/@status/d2", lambda: b"two")
    assert sorted(one.get("p/@status/**")) == [("p/@status/d1", b"one"), ("p/@status/d2", b"two")]
    assert not one.token_exists("p/@alive/d1") and two.wait_matched("p/z/y", 0.0)
    one.close()
    two.put("p/a/y", b"3")
    assert len(got) == 1  # a closed session's subscriptions are gone


class CountingSink(SinkBase):
    """A toy sink: the daemon's core knows nothing of it."""

    def __init__(self):
        self.estimates, self.measurements = [], 0

    def measurement(self, plant, seq, t, values):
        self.measurements += 1

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.estimates.append((plant, seq))


def test_a_sink_is_one_more_entry_in_the_list():
    info = read_model("rd-exp-recurrent")
    sink = CountingSink()
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"), extra_sinks=[sink])
    ys = np.full((2, 5, 1), 0.3, np.float32)
    d.stream(ys, info.h, ["a", "b"])
    assert sorted(sink.estimates) == sorted((p, k) for p in "ab" for k in range(1, 6)) and sink.measurements == 10
    assert len(d.frames("a")) == 5  # the zenoh-side publisher still publishes


def test_a_model_swap_between_rounds_loses_no_frame_and_continues_every_plant():
    info = read_model("rd-exp-recurrent")
    ys = (0.3 + 0.01 * np.arange(12, dtype=np.float32))[:, None]
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    keys = [d.daemon.keys.key(p, "y") for p in ("a", "b")]
    for k in range(6):
        for key in keys:
            d.put(key, encode_frame(k + 1, (k + 1) * info.h, ys[k]))
        d.drain()
    d.daemon.swaps.swap_model(ModelSlot.build(info))  # the same model in a new slot: estimates continue to float noise
    for k in range(6, 12):
        for key in keys:
            d.put(key, encode_frame(k + 1, (k + 1) * info.h, ys[k]))
        d.drain()
    ref = make_observer(info)
    want = np.stack([ref.push(y)[0] for y in ys])
    s = d.status()
    for p in ("a", "b"):
        got = np.stack([f.values.reshape(want.shape[1:]) for f in d.frames(p)])
        assert [f.seq for f in d.frames(p)] == list(range(1, 13))
        assert rel_l2_global(got, want) < 1e-5  # float noise (batch of 2 against 1)
        assert s["plants"][p]["resets"] == 0 and s["plants"][p]["gaps"] == 0
    assert s["generation"] == 2


def _imports(path: Path) -> set[str]:
    """The modules a file imports (`from pkg import mod` counts as pkg.mod too)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


RUNTIME = Path(__file__).parents[1] / "edge_runtime"


def _runtime_modules() -> dict[str, Path]:
    """edge_runtime's modules by dotted name (edge_runtime.core.model, ...)."""
    return {".".join(("edge_runtime", *p.relative_to(RUNTIME).with_suffix("").parts)).removesuffix(".__init__"): p
            for p in RUNTIME.rglob("*.py")}


def test_the_runtime_has_no_import_circle_and_imports_zenoh_in_one_module():
    modules = _runtime_modules()
    graph = {mod: {m for m in _imports(p) if m in modules and m != mod} for mod, p in modules.items()}
    for mod, deps in graph.items():  # depth-first: no module reaches itself
        seen, todo = set(), list(deps)
        while todo:
            m = todo.pop()
            assert m != mod, f"import circle through {mod}"
            if m not in seen:
                seen.add(m)
                todo.extend(graph.get(m, ()))
    zenoh_users = sorted(p.stem for p in modules.values() if any(m.split(".")[0] == "zenoh" for m in _imports(p)))
    assert zenoh_users == ["zenoh_transport"]
    assert not any(m.split(".")[0] in ("torch", "train", "export") for p in modules.values() for m in _imports(p))


def test_the_runtime_folders_are_layers_that_import_only_downwards():
    """Issue 35: edge_runtime/ was 35 files in one folder.  Its folders are the layers of
    docs/architecture.md's table, each with a one-line docstring; a module imports only from
    its own folder or a lower layer's."""
    import re

    doc = (Path(__file__).parents[1] / "docs" / "architecture.md").read_text()
    table = doc[doc.index("| layer | folders |"):].split("\n\n")[0].splitlines()[2:]
    layer_of = {}
    for row in table:
        cells = [c.strip() for c in row.strip("|").split("|")]
        for folder in re.findall(r"`([\w./]+)`", cells[1]):
            layer_of[folder.rstrip("/")] = int(cells[0])
    folders = sorted(p.name for p in RUNTIME.iterdir() if (p / "__init__.py").exists())
    assert sorted(f for f in layer_of if f != "cli.py") == folders, (sorted(layer_of), folders)
    for f in folders:
        text = ast.get_docstring(ast.parse((RUNTIME / f / "__init__.py").read_text())) or ""
        assert text and "\n" not in text, f"edge_runtime/{f}/__init__.py: a one-line docstring"

    def layer(mod: str) -> int:  # a folder's, or the top floor's (the package's own files: cli.py, ...)
        return layer_of.get(mod.split(".")[1], layer_of["cli.py"])
    upward = [f"{mod} -> {m}" for mod, p in _runtime_modules().items() if mod.count(".") >= 2
              for m in _imports(p) if m.startswith("edge_runtime.")
              and m.split(".")[1] != mod.split(".")[1] and layer(m) >= layer(mod)]
    assert upward == []


def test_sim_imports_nothing_above_it():
    """Issue 35: sim's command imported `edge_runtime.control.sink` for `--control neural`; the layer
    below now finds the runtime's loop observer by its entry point, and imports none of it."""
    root = Path(__file__).parents[1] / "sim"
    upward = sorted(f"{p.name}: {m}" for p in root.glob("*.py") for m in _imports(p)
                    if m.split(".")[0] in ("edge_runtime", "train", "export"))
    assert upward == []
    from importlib.metadata import entry_points

    from sim.cli import LOOP_OBSERVERS

    assert [ep.value for ep in entry_points(group=LOOP_OBSERVERS)] == ["edge_runtime.control.loop_observers:load"]


def test_no_function_in_the_runtime_is_longer_than_80_lines_and_the_daemon_only_wires():
    """Issue 35: `cli.build_parser` (166 lines), `cli._run` (101) and `demo.demo` (102) were
    past it, and `Daemon` had 41 methods; each piece now has a home of its own."""
    import ast
    from pathlib import Path

    long = []
    for path in sorted((Path(__file__).parents[1] / "edge_runtime").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80:
                long.append(f"{path.name}:{node.name} ({node.end_lineno - node.lineno + 1} lines)")
            if isinstance(node, ast.ClassDef) and node.name == "Daemon" and path.name == "daemon.py":
                methods = [m for m in node.body if isinstance(m, ast.FunctionDef)]
                assert len(methods) <= 20, [m.name for m in methods]
    assert not long, long


def _code_strings(tree):
    """The string constants of a module's code: not its docstrings, not `help=` texts."""
    import ast

    text = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            text.add(id(body[0].value))
        if isinstance(node, ast.keyword) and node.arg == "help":
            text.update(id(n) for n in ast.walk(node.value))
    return [n for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in text]


def test_the_runtime_names_no_benchmark():
    """Issue 35: the runtime did by name what a benchmark should say (`plant --benchmark arz`
    meant a metered arz-var road, the control sink built arz-var's law, replay drifted rd-var's
    lam).  It now asks the class's hooks (`sim.base.Benchmark.actuated_plant`,
    `coefficient_law`, `drift_path`, `safe_input`, ...): no module of it imports a benchmark's
    module or spells a benchmark's name (or a model name made from one) in its code."""
    import ast

    import sim

    modules = {c.__module__ for c in sim.BENCHMARKS.values() if c.__module__.startswith("sim.")} | {"sim.arz_ramp"}
    assert {"sim.rd_exp", "sim.arz", "sim.arz_var", "sim.rd_var"} <= modules  # the check knows what it looks for
    found = []
    for path in sorted((Path(__file__).parents[1] / "edge_runtime").rglob("*.py")):
        tree = ast.parse(path.read_text())
        found += [f"{path.name}: import {m}" for m in _imports(path) if m in modules]
        found += [f"{path.name}:{n.lineno}: {n.value!r}" for n in _code_strings(tree)
                  if any(n.value == b or n.value.startswith(b + "-") for b in sim.BENCHMARKS)]
    assert found == []


def test_the_runtime_imports_inside_a_function_only_where_a_comment_says_why():
    """Issue 35: lazy imports without a circle to justify them (daemon.py re-imported what its
    top imports).  An import inside a function says why on its line or the line above, or its
    module's (function's) docstring states the rule ("Imports inside ..." / "Imports here ...")."""
    import ast

    unexplained = []
    for path in sorted((Path(__file__).parents[1] / "edge_runtime").rglob("*.py")):
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        module_rule = any(w in (ast.get_docstring(tree) or "") for w in ("Imports inside", "Imports here"))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            rule = module_rule or any(w in (ast.get_docstring(fn) or "") for w in ("Imports inside", "Imports here"))
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)) and not rule:
                    said = "#" in lines[node.lineno - 1] or lines[node.lineno - 2].strip().startswith("#")
                    if not said:
                        unexplained.append(f"{path.name}:{node.lineno}")
    assert unexplained == []
