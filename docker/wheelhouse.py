"""The offline image build's wheelhouse: fetch the pinned wheels on the host, serve them on loopback.

    python3 docker/wheelhouse.py fetch [DIR]        download every wheel docker/requirements-*.txt pins
    python3 docker/wheelhouse.py serve PORT [DIR]   serve DIR on 127.0.0.1:PORT (pip --find-links)
    python3 docker/wheelhouse.py lock               re-resolve pyproject.toml's pins into docker/requirements-*.txt

Why: on a machine whose image builds cannot reach PyPI themselves (no registry, or TLS interception whose CA
must not end up in an image), the host fetches the wheels and the build installs them with
PIP_NO_INDEX=1 PIP_FIND_LINKS=http://127.0.0.1:PORT/core/ ... over `--network host`. Nothing is copied into
the build context, so no wheel lands in an image layer. Standard library only (runs before any venv).
"""

from __future__ import annotations

import functools
import http.server
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DIR = ROOT / "build" / "wheelhouse"
REQUIREMENTS = {"core": ROOT / "docker" / "requirements-core.txt", "torch": ROOT / "docker" / "requirements-agent.txt"}
# torch's CUDA runtime: pinned by torch's own metadata, installed only from PyPI's (CUDA) wheel
CUDA_PREFIXES = ("nvidia-", "cuda-", "triton")


def pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", *args], check=True)


def fetch(dest: Path) -> None:
    for name, req in REQUIREMENTS.items():
        out = dest / name
        out.mkdir(parents=True, exist_ok=True)
        pip("download", "--quiet", "--only-binary=:all:", "-r", str(req), "-d", str(out))
    print(f"wheelhouse ready: {dest}")


def serve(port: int, root: Path) -> None:
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *a, **k: None  # quiet: pip asks for every page
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
        print(f"serving {root} on http://127.0.0.1:{port}/", flush=True)
        server.serve_forever()


def _pins(folder: Path) -> list[str]:
    out = []
    for wheel in sorted(folder.glob("*.whl")):
        dist, version = wheel.name.split("-")[:2]
        out.append(f"{dist.replace('_', '-').lower()}=={version}")
    return out


def _rewrite(path: Path, pins: list[str]) -> None:
    header = [line for line in path.read_text().splitlines() if line.startswith("#")]
    path.write_text("\n".join([*header, *pins]) + "\n")


def lock() -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch = [d for d in deps if d.startswith("torch")]
    core = [d for d in deps if not d.startswith("torch")]
    with tempfile.TemporaryDirectory() as tmp:
        pip("download", "--quiet", "--only-binary=:all:", "-d", f"{tmp}/core", *core)
        pip("download", "--quiet", "--only-binary=:all:", "-d", f"{tmp}/torch", *torch)
        core_pins = _pins(Path(tmp, "core"))
        torch_pins = [p for p in _pins(Path(tmp, "torch")) if not p.startswith(CUDA_PREFIXES)]
    _rewrite(REQUIREMENTS["core"], core_pins)
    _rewrite(REQUIREMENTS["torch"], torch_pins)
    print(f"{len(core_pins)} core pins, {len(torch_pins)} agent pins written")


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("fetch", "serve", "lock"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "fetch":
        fetch(Path(argv[1]) if len(argv) > 1 else DEFAULT_DIR)
    elif argv[0] == "serve":
        serve(int(argv[1]), Path(argv[2]) if len(argv) > 2 else DEFAULT_DIR)
    else:
        lock()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
