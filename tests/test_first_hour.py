"""Issue 37, first-hour items: every command answers --version with the package's version, and
the Gymnasium environments are registered on import (0.4: `gym.make` failed until
`sim.gym_env.register()` was called by hand; no command had --version)."""
import subprocess
import sys

import pytest

from sim import __version__


@pytest.mark.parametrize("module,prog", [("edge_runtime.cli", "edge-observer"), ("sim.cli", "observer-sim"),
                                         ("train.cli", "observer-train"), ("export.cli", "export-onnx")])
def test_every_command_says_its_version(module, prog):
    r = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"{prog} {__version__}", (r.stdout, r.stderr[-300:])


@pytest.mark.parametrize("how", ["import sim.gym_env; gym.make('edge_observer/rd-exp')",
                                 "gym.make('sim.gym_env:edge_observer/arz-ramp')"])
def test_the_environments_are_registered_on_import(how):
    code = f"import gymnasium as gym\nenv = {how.split('; ')[-1]}\n" if ";" not in how else \
        f"import gymnasium as gym\n{how.split('; ')[0]}\nenv = {how.split('; ')[1]}\n"
    code += "obs, _ = env.reset(seed=0)\nprint(obs.shape)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().startswith("("), r.stderr[-500:]


def test_every_option_of_every_command_says_what_it_does():
    """Issue 37: `--seed`, `--excitation`, `--instance`, `--plant`, `--max-plants`, ... had no help."""
    import argparse

    from edge_runtime.cli import build_parser as runtime
    from sim.cli import build_parser as simulation
    from train.cli import build_parser as training

    missing = []

    def walk(parser, name):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub, p in a.choices.items():
                    walk(p, f"{name} {sub}")
            elif a.option_strings and not a.help and not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
                missing.append(f"{name} {a.option_strings[-1]}")

    for build, name in ((runtime, "edge-observer"), (simulation, "observer-sim"), (training, "observer-train")):
        walk(build(), name)
    assert missing == []
