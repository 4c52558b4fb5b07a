"""The manual: it builds strict, its key table is the key space's, every `run` flag is in its
flag table, and the README stays short."""
import os
import re
import subprocess
import sys
from pathlib import Path

from edge_runtime.cli import build_parser
from edge_runtime.wire.keys import KEY_TABLE, SUFFIXES

ROOT = Path(__file__).parents[1]
DAEMON = (ROOT / "docs" / "daemon.md").read_text()


def _table_after(text: str, header: str) -> list[list[str]]:
    lines = text[text.index(header):].splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_the_docs_build_strict(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    page = (tmp_path / "site" / "results" / "index.html").read_text()
    assert "ours beside the paper" in page  # results/README.md was included, not pasted
    assert (tmp_path / "site" / "results" / "demo.png").exists()


def test_the_key_table_is_the_key_space():
    rows = _table_after(DAEMON, "| key | direction | payload |")
    assert [(r[0].strip("`"), r[1]) for r in rows] == [(k, d) for k, d, _ in KEY_TABLE]
    for suffix in SUFFIXES:
        assert f"<prefix>/<plant>/{suffix}" in [k for k, _, _ in KEY_TABLE], suffix


def test_every_run_flag_is_in_the_flag_table():
    rows = _table_after(DAEMON, "| flag | config key | default | what |")
    documented = {flag.split()[0] for r in rows for flag in re.findall(r"`([^`]+)`", r[0])}
    keys = {r[1].strip("`") for r in rows}
    for action in build_parser().run_parser._actions:
        if action.dest == "help":
            continue
        for option in action.option_strings:
            assert option in documented, f"{option} is not in docs/daemon.md's flag table"
        if action.dest not in ("config", "print_config"):
            assert action.dest in keys, f"config key {action.dest} is not in docs/daemon.md's flag table"


def test_the_readme_is_short_and_links_the_manual():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for page in re.findall(r"\]\((docs/[a-z]+\.md)", readme):
        assert (ROOT / page).exists(), page
    assert "make test" in readme and "edge-observer run" in readme


def test_the_manuals_home_page_is_the_readme():
    """docs/index.md is the README as the manual shows it (links relative to docs/), down to
    the README's list of pages, which the manual's navigation replaces: it drifted once."""
    readme = (ROOT / "README.md").read_text().replace("](docs/", "](")
    home = (ROOT / "docs" / "index.md").read_text()
    cut = "\n## The "  # the README's "## The manual", the home page's "## The pages"
    assert home[:home.rindex(cut)] == readme[:readme.rindex(cut)]


def test_the_architecture_page_names_every_module():
    """Issue 35: docs/architecture.md's layout lists every module of the packages, the
    benchmarks and the scripts (it omitted eleven at 0.4)."""
    import re

    doc = (ROOT / "docs" / "architecture.md").read_text()
    layout = doc[doc.index("## Layout"):doc.index("Who owns what")]
    missing = []
    for folder in ("sim", "train", "export", "edge_runtime", "benchmarks", "scripts"):
        for path in sorted((ROOT / folder).glob("*.py")) + sorted((ROOT / folder).glob("*.sh")):
            if path.name != "__init__.py" and not re.search(r"(?<![\w.])" + re.escape(path.name) + r"(?!\w)", layout):
                missing.append(f"{folder}/{path.name}")
    # the runtime's folders: each module named in its own folder's lines
    under, folder = {}, None
    for line in layout.splitlines():
        m = re.match(r"^      (\w+)/\s", line)
        folder = m.group(1) if m else (None if re.match(r"^    \S", line) else folder)
        if folder:
            under[folder] = under.get(folder, "") + line
    for path in sorted((ROOT / "edge_runtime").glob("*/*.py")):
        text = under.get(path.parent.name, "")
        if path.name != "__init__.py" and not re.search(r"(?<![\w.])" + re.escape(path.name) + r"(?!\w)", text):
            missing.append(f"edge_runtime/{path.parent.name}/{path.name}")
    assert not missing, f"not in docs/architecture.md's layout: {missing}"


def test_the_readme_counts_the_shipped_models():
    """Issue 37: the README said "nine models" while 13 shipped."""
    import re

    from edge_runtime.core.model import shipped_models

    words = {"nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "thirteen": 13, "fourteen": 14, "fifteen": 15}
    said = re.search(r"model zoo \((\w+) models\)", (ROOT / "README.md").read_text()).group(1)
    assert words[said] == len(shipped_models()), (said, len(shipped_models()))
