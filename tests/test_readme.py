"""The README's "write your own variant" example runs as written."""

from __future__ import annotations

import math
import re

from conftest import REPO_ROOT, run_python


def test_write_your_own_variant_example_runs():
    text = (REPO_ROOT / "README.md").read_text()
    block = re.search(r"<!-- readme-example:start -->\s*```python\n(.*?)```", text, re.S)
    assert block, "README example block not found"
    out = run_python(block.group(1), cwd=REPO_ROOT).stdout.split()
    loss, shape = float(out[-2]), out[-1]
    assert math.isfinite(loss) and loss > 0
    assert shape == "(16,)"  # the gate of scale 2 has F_add(2)'s 2C = 16 channels
