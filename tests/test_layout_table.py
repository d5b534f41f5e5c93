"""docs/layout.md's table is what `tests/layout_table.py` prints for this checkout."""

import re
from pathlib import Path

from layout_table import layout_table

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- layout:start -->", "<!-- layout:end -->"


def test_the_layout_table_is_the_modules_first_docstring_lines():
    layout = (ROOT / "docs" / "layout.md").read_text()
    found = re.findall(re.escape(START) + r"\n(.*?)" + re.escape(END), layout, flags=re.S)
    assert len(found) == 1, f"docs/layout.md: expected one table between {START} and {END}, found {len(found)}"
    assert found[0] == layout_table(ROOT), "docs/layout.md's table is stale: paste `python tests/layout_table.py`"


def test_a_module_added_without_a_row_makes_the_table_stale(tmp_path):
    # The check above must be able to fail: a new module changes what layout_table prints.
    for folder in ("torch_gtddp", "models", "training"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "__init__.py").write_text('"""A folder."""\n')
    before = layout_table(tmp_path)
    (tmp_path / "torch_gtddp" / "new.py").write_text('"""Something new."""\n')
    after = layout_table(tmp_path)
    assert after != before and "| `torch_gtddp/new.py` | Something new. |" in after
