"""Helpers of the bad-input corpus (tests/test_bad_inputs.py) and the fault tests.

:func:`build_world` writes, once per test module, a tiny simulated dataset (one campaign, two
strips, 64x48 px cameras, exact label PNGs, gt_label), its transfer output and a trained flip
model. A case copies what it spoils into its own folder, runs one tool as a child process
(``sys.executable -m tools.<x>``) under an address-space limit and :func:`check_refused` asserts
the promises of docs/reliability.md: exit 2, exactly one ``error:`` line with a fix part, no
traceback, nothing written outside the output directory, no existing file changed, no
temporary file left.
"""

from __future__ import annotations

import hashlib
import os
import re
import resource
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Address space a child may map. Imports of numpy/laspy/lightgbm/open3d reserve ~2-3 GiB of
#: virtual memory; a tool that tried to allocate for a bogus size (a 100 000 x 100 000 render, a
#: header claiming 10^12 points) would hit this instead of the machine's memory.
CHILD_ADDRESS_SPACE = 6 << 30
ERROR_LINE = re.compile(r"^error: (?P<where>.+?): (?P<what>.+); (?P<fix>\S.*)$")


def _limit_memory():  # runs in the child before exec
    resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE, CHILD_ADDRESS_SPACE))


@dataclass
class Result:
    rc: int
    stdout: str
    stderr: str
    argv: list

    def __str__(self):
        return f"$ {' '.join(map(str, self.argv))}\nrc={self.rc}\n--- stderr\n{self.stderr[-3000:]}\n--- stdout\n{self.stdout[-1500:]}"


def run_tool(tool: str, argv, cwd: Path, timeout: float = 600, env: dict | None = None) -> Result:
    """``python -m tools.<tool> argv`` in ``cwd`` with this checkout first on the path."""
    full = [sys.executable, "-m", f"tools.{tool}", *map(str, argv)]
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e.setdefault("OMP_NUM_THREADS", "1")
    e.update(env or {})
    proc = subprocess.run(full, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=e,
                          preexec_fn=_limit_memory)
    return Result(proc.returncode, proc.stdout, proc.stderr, full)


def snapshot(*roots: Path) -> dict[str, str]:
    """Relative path -> content hash of every file under ``roots`` (links not followed)."""
    out = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if p.is_file() and not p.is_symlink():
                out[str(p)] = hashlib.blake2b(p.read_bytes(), digest_size=16).hexdigest()
    return out


def temporaries(*roots: Path) -> list[str]:
    return [str(p) for root in roots for p in Path(root).rglob("*") if p.name.startswith((".lt-tmp-", ".lt-lock"))]


def check_refused(res: Result, before: dict, after: dict, out_dir: Path, roots) -> None:
    """The corpus promises for one refused input (see module docstring)."""
    assert res.rc == 2, res
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res
    m = ERROR_LINE.match(lines[0])
    assert m, f"error line lacks 'where: what; fix': {lines[0]!r}\n{res}"
    assert "internal error" not in lines[0], res
    assert "np.float64(" not in lines[0] and "np.int64(" not in lines[0], lines[0]
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout, res
    assert not [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith(("error:", "warning:"))], \
        f"stderr has lines besides the error line:\n{res}"
    out = str(Path(out_dir)) + os.sep
    changed = [k for k, v in before.items() if after.get(k) != v]
    assert not changed, f"existing files changed or removed: {changed}\n{res}"
    new = [k for k in after if k not in before and not k.startswith(out)]
    assert not new, f"files written outside the output directory: {new}\n{res}"
    left = temporaries(*roots)
    assert not left, f"temporary files left: {left}\n{res}"


# -- the shared tiny world ---------------------------------------------------------------------------

@dataclass
class World:
    root: Path
    dataset: Path          # directory with dataset.toml
    transfer: Path         # lt-transfer output of the dataset
    model: Path            # lt-clean flip model sidecar (.json)
    transforms: Path       # a valid transforms.json (identity per tile) for the campaign


def build_world(root: Path) -> World:
    """The module's tiny dataset and the outputs other tools consume (built in-process, once)."""
    import json

    from toolkit.transfer.synthetic import write_dataset
    from tools import clean as lt_clean
    from tools import transfer as lt_transfer

    root = Path(root)
    ds = write_dataset(root / "dataset", seed=3, length=8.0, strips=2, points_per_line=100,
                       image_size=(64, 48), focal=45.0)
    out = root / "transfer"
    assert lt_transfer.run(["--dataset", str(ds), "--out", str(out), "-q"]) == 0
    model = root / "models" / "flip"
    assert lt_clean.run(["train", "--in", str(out), "--method", "flip", "--no-v", "--model", str(model),
                         "--max-points", "4000", "--n-iter", "0", "-q"]) == 0
    transforms = root / "transforms.json"
    transforms.write_text(json.dumps({
        "format": "lt-align-transforms/1", "reference": "c0", "tile_size": 25.0, "tile_origin": [0.0, 0.0],
        "campaigns": {"c0": {"tiles": [{"tile": [0, 0], "matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                     [0, 0, 0, 1]]}]}}}))
    return World(root, ds, out, model.with_name("flip.json"), transforms)


def copy_dataset(world: World, dest: Path) -> Path:
    """A private copy of the dataset (hard links would let a case spoil the shared one)."""
    shutil.copytree(world.dataset, dest)
    return dest


def edit_manifest(dataset: Path, edit) -> None:
    """Apply ``edit(manifest_dict)`` to ``dataset/dataset.toml``."""
    import tomllib

    import tomli_w

    path = Path(dataset) / "dataset.toml"
    data = tomllib.loads(path.read_text())
    edit(data)
    path.write_text(tomli_w.dumps(data))


def shift_strips(dataset: Path, offset) -> None:
    """Move every strip of the dataset's campaign by ``offset`` metres (points far from the trajectory)."""
    from toolkit.io.las import read_points, write_points

    for p in sorted((Path(dataset) / "c0").glob("strip_*.laz")):
        cloud = read_points(p)
        for axis, v in zip("xyz", offset):
            cloud.data[axis] += v
        write_points(p, cloud, overwrite=True)
