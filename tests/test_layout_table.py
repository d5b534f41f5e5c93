"""The README's layout table is what `tests/layout_table.py` prints for this checkout."""

import re
from pathlib import Path

from layout_table import layout_table

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- layout:start -->", "<!-- layout:end -->"


def test_the_readme_layout_table_is_the_modules_first_docstring_lines():
    readme = (ROOT / "README.md").read_text()
    found = re.findall(re.escape(START) + r"\n(.*?)" + re.escape(END), readme, flags=re.S)
    assert len(found) == 1, f"README.md: expected one table between {START} and {END}, found {len(found)}"
    assert found[0] == layout_table(ROOT), "README.md's layout table is stale: paste `python tests/layout_table.py`"
