"""mkdocs hook: the figures under results/ become part of the site (pages link them as
`results/<name>.png`), so nothing is copied into docs/ by hand.  The tables of results/*.md
are included into the pages with pymdownx.snippets (`--8<-- "results/<name>.md"`)."""
from pathlib import Path

from mkdocs.structure.files import File


def on_files(files, config):
    root = Path(config.config_file_path).parent
    for png in sorted((root / "results").glob("*.png")):
        files.append(File.generated(config, f"results/{png.name}", abs_src_path=str(png)))
    return files
