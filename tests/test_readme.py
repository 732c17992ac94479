"""Every Python block of README.md runs as written (issue 11).

Each ```python block is executed in a fresh namespace, in order, with exactly
the names and signatures it shows. The only change is the *size knob* below:
literal sizes that would make the test slow (optimiser steps, seed counts) are
replaced by small ones — textually, and each replacement must match (a block
that no longer contains a listed size fails, so the table cannot rot). Shapes
and sizes do not change which code runs, only how long it takes.
"""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: README size → test size. Applied to every block; a listed pattern must occur in some block.
SIZE_KNOB = {
    "steps=100": "steps=2",
    "n_seeds=256": "n_seeds=4",
    "n_seeds=16": "n_seeds=2",
    "seed_keys(0, 16)": "seed_keys(0, 2)",
    "val_seeds=32": "val_seeds=2",
}


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line number, code)`` of every fenced ```python block."""
    out = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M):
        out.append((text[: m.start()].count("\n") + 1, m.group(1)))
    return out


BLOCKS = python_blocks((ROOT / "README.md").read_text())


def shrink(code: str) -> str:
    for big, small in SIZE_KNOB.items():
        code = code.replace(big, small)
    return code


def test_readme_has_python_blocks_and_the_knob_matches():
    assert len(BLOCKS) >= 1
    text = "\n".join(code for _, code in BLOCKS)
    unused = [k for k in SIZE_KNOB if k not in text]
    assert not unused, f"SIZE_KNOB entries no README block uses (update the table): {unused}"


@pytest.mark.parametrize("line,code", BLOCKS, ids=[f"line{n}" for n, _ in BLOCKS])
def test_readme_block_runs(line, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    ns = {"__name__": f"readme_line{line}"}
    exec(compile(shrink(code), f"README.md:{line}", "exec"), ns)  # noqa: S102
