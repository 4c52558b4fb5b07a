"""Which wheel pip picks for every runtime dependency on each target platform, without
installing anything: `pip install --dry-run --report` with `--platform/--python-version
--only-binary=:all:` (what `pip download --platform` resolves, without the download).
Writes results/platforms.md.  Needs the index (PyPI); about 3 minutes.

    python scripts/platform_tags.py [--out results/platforms.md]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

RUNTIME = ("numpy", "scipy", "onnxruntime", "eclipse-zenoh", "rerun-sdk", "prometheus-client", "mcap", "lz4", "zstandard",
           "matplotlib", "tqdm")
ARCHES = ("x86_64", "aarch64")
PYTHONS = ("3.10", "3.11", "3.12", "3.13")
GLIBC = ("manylinux2014", "manylinux_2_17", "manylinux_2_28", "manylinux_2_34")  # a glibc 2.34 box (Debian 12: 2.36)


def picked(pkg: str, arch: str, py: str, target: str) -> str:
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--dry-run", "--ignore-installed", "--no-deps",
           "--report", "-", "--python-version", py, "--only-binary=:all:", "--target", target, pkg]
    for g in GLIBC:
        cmd += ["--platform", f"{g}_{arch}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        return "no wheel"
    (item,) = json.loads(r.stdout)["install"]
    name = item["download_info"]["url"].rsplit("/", 1)[1][:-len(".whl")]
    _, version, py_tag, abi, plat = name.split("-", 4)
    return f"{version} `{py_tag}-{abi}-{plat}`"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/platforms.md")
    args = ap.parse_args()
    lines = ["| dependency | " + " | ".join(f"{a} py{p}" for a in ARCHES for p in PYTHONS) + " |",
             "|---|" + "---|" * (len(ARCHES) * len(PYTHONS))]
    with tempfile.TemporaryDirectory() as target:
        for pkg in RUNTIME:
            cells = [picked(pkg, a, p, target) for a in ARCHES for p in PYTHONS]
            lines.append(f"| {pkg} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    head = (f"Wheels pip picks (newest, no constraints) for the runtime's dependencies, glibc up to 2.34, "
            f"by `scripts/platform_tags.py` with pip {subprocess.run([sys.executable, '-m', 'pip', '--version'], capture_output=True, text=True).stdout.split()[1]}:\n\n")
    with open(args.out, "w") as f:
        f.write(head + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
