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
import json
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DIR = ROOT / "build" / "wheelhouse"
DOCKER = ROOT / "docker"
# folder of the wheelhouse -> the pins it holds. "cuda": the CUDA libraries PyPI's torch wheel links against,
# installed in the image only with that wheel (docker/install_torch.py says which, and why not all it requires)
REQUIREMENTS = {"core": DOCKER / "requirements-core.txt", "torch": DOCKER / "requirements-agent.txt",
                "cuda": DOCKER / "requirements-cuda-runtime.txt"}
CUDA_PREFIXES = ("nvidia-", "cuda-", "triton")
# torch's CPU build is only on PyTorch's own index; tried first, PyPI's (CUDA) wheel where it cannot be reached
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"


def pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", *args], check=True)


def fetch(dest: Path) -> None:
    """Every pinned wheel into dest/<folder>. Each pin file is a whole closure: no resolving past core's."""
    core, torch, cuda = (dest / name for name in REQUIREMENTS)
    for folder in (core, torch, cuda):
        folder.mkdir(parents=True, exist_ok=True)
    download = ("download", "--quiet", "--only-binary=:all:")
    pip(*download, "-r", str(REQUIREMENTS["core"]), "-d", str(core))
    torch_pins = _pins(REQUIREMENTS["torch"])
    cpu = subprocess.run([sys.executable, "-m", "pip", *download, "--no-deps", "--retries", "0", "--timeout", "15",
                          "--index-url", TORCH_CPU_INDEX, f"torch=={torch_pins['torch']}", "-d", str(torch)],
                         capture_output=True, text=True)
    if cpu.returncode == 0:
        print("wheelhouse: torch's CPU wheel")
    else:
        print("wheelhouse: PyTorch's CPU index cannot be reached: PyPI's (CUDA) torch wheel, and the CUDA libraries"
              " it links (docker/requirements-cuda-runtime.txt)")
        pip(*download, "--no-deps", "-r", str(REQUIREMENTS["cuda"]), "-d", str(cuda))
    pip(*download, "--no-deps", "-d", str(torch), *(f"{n}=={v}" for n, v in torch_pins.items()
                                                    if n != "torch" or cpu.returncode != 0))
    print(f"wheelhouse ready: {dest}")


def _pins(path: Path) -> dict[str, str]:
    pairs = (line.split("==") for line in path.read_text().splitlines() if line and not line.startswith("#"))
    return {name: version for name, version in pairs}


def _resolve(*requirements: str) -> dict[str, str]:
    """The closure of requirements on this platform, as name -> version, from pip's resolver alone (wheel
    metadata; nothing installed, and no multi-GB CUDA wheel downloaded where the index serves metadata)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        pip("install", "--quiet", "--dry-run", "--ignore-installed", "--only-binary=:all:", "--report", str(report),
            *requirements)
        installs = json.loads(report.read_text())["install"]
    return {re.sub(r"[-_.]+", "-", i["metadata"]["name"]).lower(): i["metadata"]["version"] for i in installs}


def _rewrite(path: Path, pins: dict[str, str]) -> None:
    header = [line for line in path.read_text().splitlines() if line.startswith("#")]
    path.write_text("\n".join([*header, *(f"{n}=={v}" for n, v in sorted(pins.items()))]) + "\n")


def lock() -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_dep = [d for d in deps if d.startswith("torch")]
    core = _resolve(*(d for d in deps if not d.startswith("torch")))
    torch = _resolve(*torch_dep)
    pure = {n: v for n, v in torch.items() if not n.startswith(CUDA_PREFIXES)}
    sys.path.insert(0, str(DOCKER))
    from install_torch import NOT_LOADED_ON_CPU

    cuda = {n: v for n, v in torch.items() if n.startswith(CUDA_PREFIXES) and n not in NOT_LOADED_ON_CPU}
    for path, pins in ((REQUIREMENTS["core"], core), (REQUIREMENTS["torch"], pure), (REQUIREMENTS["cuda"], cuda)):
        _rewrite(path, pins)
    print(f"{len(core)} core pins, {len(pure)} agent pins, {len(cuda)} CUDA runtime pins written")


def serve(port: int, root: Path) -> None:
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *a, **k: None  # quiet: pip asks for every page
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
        print(f"serving {root} on http://127.0.0.1:{port}/", flush=True)
        server.serve_forever()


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
