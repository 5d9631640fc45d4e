"""The README's "Library use" example runs as written (a doctest): simulate, transfer, evaluate
through the public API, and the printed mean IoU is the one the ``lt-*`` commands give."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def library_section() -> str:
    text = README.read_text(encoding="utf-8")
    start = text.index("## Library use")
    end = text.index("\n## ", start + 1)
    return text[start:end]


def test_the_example_is_short_and_complete():
    blocks = re.findall(r"```python\n(.*?)```", library_section(), re.S)
    assert len(blocks) == 1
    statements = [line for line in blocks[0].splitlines() if line.startswith(">>> ")]
    assert len(statements) <= 6
    assert any("toolkit.transfer.run" in s for s in statements)
    assert any("toolkit.evaluation.run" in s for s in statements)


@pytest.mark.slow
def test_library_use_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TMPDIR", str(tmp_path))     # tempfile.mkdtemp() inside the example
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", None)
    block = re.findall(r"```python\n(.*?)```", library_section(), re.S)[0]
    test = doctest.DocTestParser().get_doctest(block, {}, "README.md: Library use", str(README), 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    out = []
    runner.run(test, out=out.append)
    assert runner.failures == 0, "".join(out)
    assert runner.tries >= 5
