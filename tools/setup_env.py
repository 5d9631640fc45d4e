"""Install the project into a virtual environment without pulling a CUDA torch by accident.

Run by ``make setup`` with the venv's own Python (standard library and pip only)::

    .venv/bin/python tools/setup_env.py                 # TORCH=auto: CPU build unless a GPU is present
    .venv/bin/python tools/setup_env.py --torch gpu     # PyPI's default (CUDA) build, extra ``gpu``
    .venv/bin/python tools/setup_env.py --plan          # print the pip commands as JSON, install nothing

Why: the ``segment`` extra caps torch (``<=2.14.1``), and on Linux x86-64 PyPI's torch is a CUDA
build with ~3 GB of ``nvidia-*`` wheels. A range lets pip take the newest release, which is that
CUDA build even where a CPU wheel lies on disk. So on a machine without an NVIDIA GPU the torch
wheel is chosen here, explicitly, in this order:

1. a local CPU wheel (``torch-<v>+cpu-<python tag>-...-<machine>.whl``) in ``--wheels`` or
   ``$PIP_FIND_LINKS`` that satisfies the project's torch range — the newest such file;
2. PyTorch's CPU index (``https://download.pytorch.org/whl/cpu``) — the smallest build offered;
3. where PyPI's default build is itself CPU-only (macOS, Linux on ARM): PyPI;
4. otherwise no torch at all: the project installs without the ``segment`` extra (segmentation
   then says which extra it needs) and the script says so.

It then installs ``-e .[all]`` in the same pip command as the chosen wheel (so the resolver sees
torch satisfied), refuses a CPU install that holds any ``nvidia-*`` package, and prints one line
with the torch build and the venv's size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
DEFAULT_WHEEL_DIRS = ("/opt/wheels",)


def torch_requirement(pyproject: Path = ROOT / "pyproject.toml") -> str:
    """The torch requirement of the ``segment`` extra, e.g. ``torch>=2.2,<=2.14.1``."""
    import tomllib

    extras = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["optional-dependencies"]
    for req in extras.get("segment", []):
        if re.match(r"torch\b", req):
            return req.replace(" ", "")
    return "torch"


def _version_tuple(text: str) -> tuple:
    return tuple(int(p) for p in re.findall(r"\d+", text.split("+")[0])[:3])


def satisfies(version: str, requirement: str) -> bool:
    """Does ``version`` (e.g. ``2.13.0+cpu``) meet the comparisons of ``requirement``?

    >>> satisfies("2.13.0+cpu", "torch>=2.2,<=2.14.1"), satisfies("2.15.0", "torch>=2.2,<=2.14.1")
    (True, False)
    """
    v = _version_tuple(version)
    ops = {">=": lambda a, b: a >= b, "<=": lambda a, b: a <= b, ">": lambda a, b: a > b,
           "<": lambda a, b: a < b, "==": lambda a, b: a == b, "!=": lambda a, b: a != b}
    for op, bound in re.findall(r"(>=|<=|==|!=|<|>)([0-9][0-9.]*)", requirement):
        b = _version_tuple(bound)
        n = max(len(v), len(b))
        if not ops[op](v + (0,) * (n - len(v)), b + (0,) * (n - len(b))):
            return False
    return True


def wheel_dirs(extra: list[str]) -> list[Path]:
    dirs = list(extra) + os.environ.get("PIP_FIND_LINKS", "").split() + list(DEFAULT_WHEEL_DIRS)
    out = []
    for d in dirs:
        p = Path(d.removeprefix("file://"))
        if p.is_dir() and p not in out:
            out.append(p)
    return out


def local_cpu_wheel(dirs: list[Path], requirement: str) -> Path | None:
    """The newest local ``torch-*+cpu`` wheel for this Python and machine within ``requirement``."""
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    machine = platform.machine().lower()
    best = None
    for d in dirs:
        for whl in d.glob("torch-*+cpu-*.whl"):
            m = re.match(r"torch-([^-]+)-([^-]+)-([^-]+)-(.+)\.whl$", whl.name)
            if not m or m.group(2) != tag or machine not in m.group(4).lower():
                continue
            version = m.group(1)
            if satisfies(version, requirement) and (best is None or _version_tuple(version) > _version_tuple(best[0])):
                best = (version, whl)
    return best[1] if best else None


def has_nvidia_gpu() -> bool:
    smi = shutil.which("nvidia-smi")
    if not smi:
        return False
    try:
        out = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0 and "GPU" in out.stdout


def pypi_torch_is_cpu() -> bool:
    """PyPI's default torch wheel carries CUDA on Linux x86-64 and Windows, not elsewhere."""
    system, machine = platform.system(), platform.machine().lower()
    return not ((system == "Linux" and machine in ("x86_64", "amd64")) or system == "Windows")


def plan(mode: str, dirs: list[Path], project: str = ".") -> dict:
    """The pip argument lists to run, in order, and what they install."""
    req = torch_requirement()
    if mode == "auto":
        mode = "gpu" if has_nvidia_gpu() else "cpu"
    if mode == "gpu":
        return {"mode": "gpu", "torch_source": "PyPI (default build, CUDA on Linux x86-64)",
                "steps": [["install", "-e", f"{project}[all,gpu]"]], "fallback": None}
    if mode == "none":
        return {"mode": "none", "torch_source": "none (TORCH=none)",
                "steps": [["install", "-e", f"{project}[open3d,test]"]], "fallback": None}
    wheel = local_cpu_wheel(dirs, req)
    if wheel is not None:
        # One resolver run: the file satisfies the torch range, so nothing asks PyPI for torch.
        return {"mode": "cpu", "torch_source": f"local CPU wheel {wheel}",
                "steps": [["install", str(wheel), "-e", f"{project}[all]"]], "fallback": None}
    if pypi_torch_is_cpu():
        return {"mode": "cpu", "torch_source": "PyPI (CPU-only build on this platform)",
                "steps": [["install", "-e", f"{project}[all]"]], "fallback": None}
    return {"mode": "cpu", "torch_source": f"PyTorch's CPU index {CPU_INDEX}",
            "steps": [["install", req, "--index-url", CPU_INDEX], ["install", "-e", f"{project}[all]"]],
            # The CPU index unreachable: no torch rather than PyPI's CUDA build.
            "fallback": {"torch_source": "none (no CPU build reachable; segmentation needs the segment extra)",
                         "steps": [["install", "-e", f"{project}[open3d,test]"]]}}


def pip(args: list[str], quiet: bool = True) -> int:
    cmd = [sys.executable, "-m", "pip"] + args + (["-q"] if quiet else [])
    print("$ pip " + " ".join(args), flush=True)
    return subprocess.call(cmd, cwd=ROOT)


def installed() -> dict[str, str]:
    out = subprocess.run([sys.executable, "-m", "pip", "list", "--format", "json"], capture_output=True,
                         text=True, check=True).stdout
    return {p["name"].lower(): p["version"] for p in json.loads(out)}


def tree_size(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p):
                total += os.path.getsize(p)
    return total


def describe_torch() -> str:
    code = ("import torch; cuda = torch.version.cuda; "
            "print(torch.__version__, 'CUDA ' + cuda if cuda else 'CPU-only')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    return " ".join(r.stdout.split()[:1]) + f" ({' '.join(r.stdout.split()[1:])})" if r.returncode == 0 \
        else "not installed"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--torch", choices=("auto", "cpu", "gpu", "none"), default=os.environ.get("TORCH", "auto") or "auto")
    p.add_argument("--wheels", action="append", default=[], help="directory with local wheels (repeatable)")
    p.add_argument("--plan", action="store_true", help="print the pip commands as JSON and install nothing")
    args = p.parse_args(argv)
    chosen = plan(args.torch, wheel_dirs(args.wheels))
    if args.plan:
        print(json.dumps(chosen, indent=2))
        return 0
    print(f"torch: {chosen['mode']} set-up, from {chosen['torch_source']}", flush=True)
    for step in chosen["steps"]:
        if pip(step) != 0:
            if chosen["fallback"] is None:
                print("error: setup: pip failed (see above); fix the cause and rerun make setup", file=sys.stderr)
                return 1
            print(f"torch: {chosen['torch_source']} failed; installing without torch instead", flush=True)
            chosen = {**chosen, **chosen["fallback"], "fallback": None}
            if any(pip(s) != 0 for s in chosen["steps"]):
                print("error: setup: pip failed (see above); fix the cause and rerun make setup", file=sys.stderr)
                return 1
            break
    packages = installed()
    cuda = sorted(n for n in packages if n.startswith("nvidia-"))
    venv = Path(sys.prefix)
    size = tree_size(venv) / 1e9
    print(f"torch: {describe_torch()}; {venv.name} holds {len(packages)} packages, {size:.2f} GB", flush=True)
    if chosen["mode"] != "gpu" and cuda:
        print(f"error: setup: a CPU set-up installed {len(cuda)} CUDA packages ({', '.join(cuda[:3])}, ...); "
              "remove the venv and rerun make setup, or use TORCH=gpu on purpose", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
