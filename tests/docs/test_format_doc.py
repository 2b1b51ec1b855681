"""docs/format.md: its key tables are the models' keys, each in one section."""

import importlib.util
import re
from pathlib import Path

from mpdopt_cli.spec import keys_table_markdown

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("format_doc", ROOT / "scripts" / "format_doc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_key_tables_are_drawn_from_the_models():
    doc = (ROOT / "docs" / "format.md").read_text(encoding="utf-8")
    assert _script().render(doc) == doc, "run scripts/format_doc.py"


def test_every_key_is_documented_in_exactly_one_section():
    doc = (ROOT / "docs" / "format.md").read_text(encoding="utf-8")
    documented = re.findall(r"^\| `([^`]+)` \|", doc, flags=re.M)
    every = re.findall(r"^\| `([^`]+)` \|", keys_table_markdown(), flags=re.M)
    assert sorted(documented) == sorted(every)
    assert len(set(documented)) == len(documented)


def test_sections_are_the_eight_the_code_refers_to():
    doc = (ROOT / "docs" / "format.md").read_text(encoding="utf-8")
    numbers = [int(n) for n in re.findall(r"^## (\d)\. ", doc, flags=re.M)]
    assert numbers == list(range(1, 9))
    # a section's table holds its own keys: the guard is in section 7's
    seven = doc.split("## 7. ")[1].split("## 8. ")[0]
    assert "`phases[].guard`" in seven and "`mpc.sample_time`" not in seven
