"""docs/cli.md is generated from the parsers: it must not drift from them."""

import functools
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def _generator():
    spec = importlib.util.spec_from_file_location("gen_cli_docs", ROOT / "scripts" / "gen_cli_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@functools.lru_cache(maxsize=None)
def _rendered() -> str:
    return _generator().render()


def test_cli_docs_match_the_parsers():
    expected = _rendered()
    assert (ROOT / "docs" / "cli.md").read_text() == expected, "docs/cli.md is stale: run python scripts/gen_cli_docs.py"


def test_every_console_script_has_a_section():
    text = _rendered()
    for name, _ in _generator().console_scripts():
        assert f"## `{name}`" in text
