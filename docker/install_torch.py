"""The agent image's torch: installed from its pins, with CUDA libraries only where the wheel links them.

    python install_torch.py REQUIREMENTS CUDA_RUNTIME_REQUIREMENTS

torch's CPU wheel (PyTorch's own index: the online build) needs nothing but the pure-Python pins. PyPI's torch
wheel is the CUDA build: its shared objects link a dozen CUDA libraries, and `import torch` refuses without
them (measured: "libcublasLt.so.*[0-9] not found"), even on a machine with no GPU. Its metadata also requires
triton, cuda-bindings and cuSOLVER, which nothing loads on the CPU (triton is torch.compile's GPU code
generator; cuSOLVER is opened only by CUDA linear algebra): those are not installed, saving ~1.35 GB. Both pin files are installed with --no-deps (each is a whole closure), then this script fails
the build unless pip's check finds nothing missing but those, and one Adam step of a small network runs.
Runs inside the image build (docker/Dockerfile, stage deps-agent): standard library only.
"""

from __future__ import annotations

import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

# torch's requirements that the CPU never loads (see the docstring); a missing one of these is not an error
NOT_LOADED_ON_CPU = ("triton", "cuda-bindings", "cuda-toolkit", "cuda-pathfinder", "nvidia-cusolver")


def pip(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True)
    if out.returncode != 0 and args[0] != "check":
        sys.exit(f"pip {' '.join(args)} failed:\n{out.stdout}\n{out.stderr}")
    return out.stdout


def is_cuda_build() -> bool:
    """Whether the installed torch wheel is a CUDA build, read from torch/version.py without importing torch."""
    files = metadata.distribution("torch").files or []
    version_py = next(f for f in files if str(f) == "torch/version.py")
    match = re.search(r"^cuda\s*(?::\s*\S+)?\s*=\s*(.+)$", Path(version_py.locate()).read_text(), re.M)
    return match is not None and match.group(1).strip() not in ("None", "''", '""')


def missing_requirements() -> list[str]:
    """pip check's complaints, less torch's requirements in NOT_LOADED_ON_CPU."""
    lines = [line for line in pip("check").splitlines() if line and not line.startswith("No broken requirements")]
    pattern = re.compile(r"^torch \S+ requires (" + "|".join(map(re.escape, NOT_LOADED_ON_CPU)) + r")")
    return [line for line in lines if not pattern.match(line)]


def one_training_step() -> str:
    import torch

    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 4))
    optimiser = torch.optim.Adam(net.parameters())
    loss = net(torch.randn(32, 8)).pow(2).mean()
    loss.backward()
    optimiser.step()
    return f"torch {torch.__version__} (CUDA available: {torch.cuda.is_available()}), loss {loss.item():.4f}"


def main(requirements: str, cuda_runtime: str) -> None:
    pip("install", "--quiet", "--no-deps", "-r", requirements)
    cuda = is_cuda_build()
    if cuda:
        pip("install", "--quiet", "--no-deps", "-r", cuda_runtime)
    if missing := missing_requirements():
        sys.exit("missing requirements:\n" + "\n".join(missing))
    print(f"{'CUDA' if cuda else 'CPU'} wheel: {one_training_step()}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
