"""Write the project's installed-distribution metadata (PEP 376 .dist-info: METADATA and entry_points.txt) from
pyproject.toml, next to the code an image runs from its PYTHONPATH (/app/src), so that `importlib.metadata` finds
the entry points (the policies, engines, commands and benchmarks: src/twinloop/plugins.py, policies.py) without
building and installing the project in the image. Standard library only.

    python dist_info.py PYPROJECT DEST
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def write_dist_info(pyproject: Path, dest: Path) -> Path:
    project = tomllib.loads(pyproject.read_text())["project"]
    info = dest / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    groups = {**project.get("entry-points", {}), "console_scripts": project.get("scripts", {})}
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in entries.items()) + "\n"
        for group, entries in groups.items() if entries))
    return info


if __name__ == "__main__":
    print(write_dist_info(Path(sys.argv[1]), Path(sys.argv[2])))
