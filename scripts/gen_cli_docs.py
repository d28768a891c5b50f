"""Write ``docs/cli.md`` from the console scripts' own ``--help`` texts.

Every entry of ``[project.scripts]`` in ``pyproject.toml`` gets a section, in that order, and so does each
sub-command of a script whose parser has sub-commands. The help texts are rendered at a fixed width so the
page does not depend on the terminal. ``tests/test_cli_docs.py`` fails when the checked-in page is stale.

    python scripts/gen_cli_docs.py            # rewrite docs/cli.md
    python scripts/gen_cli_docs.py --check    # exit 1 when docs/cli.md differs from the parsers
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "cli.md"
WIDTH = 110  # columns argparse wraps the help texts at

# One line per console script for the table at the top; a script missing here fails the generator, so a new
# command cannot land without its summary.
SUMMARY = {
    "pdms-score": "score trajectory CSVs against scoring caches or NAVSIM metric-cache folders (PDMS v1.1, EPDMS v2.2)",
    "pdms-eval": "run an agent on a split, score with the PDM score, NAVSIM result CSV, BEV pictures, resumable",
    "navsim-bridge": "`cache`: scoring caches of a split; `synth`: the synthetic world",
    "diffadapter-train": "SFT of the trainable modules (DDPM objective), one process or torchrun",
    "diffadapter-rft": "DiffGRPO reinforcement fine-tuning from an SFT checkpoint",
    "diffadapter-demo": "the README's demo: synthetic world, agent training, evaluation table",
    "diffadapter-tiny-backbone": "write the tiny offline Qwen3-VL backbone to a directory",
    "diffadapter-pretrain-vlm": "pretrain the mini driving-VLM on the synthetic world's questions and answers",
    "diffadapter-paper-trends": "the paper's studies (ablation, interfaces, K, denoising steps, DiffGRPO) on the mini-VLM, report with intervals",
}

PREAMBLE = """\
Every console script of the distribution, with its `--help` text (the texts are the reference; this page is
generated from them by `python scripts/gen_cli_docs.py`, and a test fails when it is stale). All commands exit
with status 0 on success and print a one-line `<command>: error: ...` and a non-zero status on bad input, never
a traceback.
"""

ENVIRONMENT = """\
Environment variables read by the data commands (flags take precedence): `OPENSCENE_DATA_ROOT`
(`--data-root`), `NUPLAN_MAPS_ROOT` (`--maps-root`, else `<data-root>/maps`), `NAVSIM_EXP_ROOT`
(`--exp-root`: default home of caches and outputs), `NAVSIM_DEVKIT_ROOT` (NAVSIM's scene filters, so that
`--split navtest` finds NAVSIM's navtest).
"""


def console_scripts() -> list[tuple[str, str]]:
    """``(command, "module:function")`` in ``pyproject.toml`` order."""
    with open(ROOT / "pyproject.toml", "rb") as fh:
        return list(tomllib.load(fh)["project"]["scripts"].items())


def help_text(entry: str, argv: list[str]) -> str:
    """What ``<entry> *argv --help`` prints, at ``WIDTH`` columns."""
    module_name, func_name = entry.split(":")
    main = getattr(importlib.import_module(module_name), func_name)
    out = io.StringIO()
    previous = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)
    try:
        with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
            main([*argv, "--help"])
    finally:
        if previous is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = previous
    return out.getvalue().rstrip() + "\n"


def subcommands(entry: str) -> list[str]:
    """Sub-command names of a script whose module exposes ``build_parser`` with sub-parsers."""
    build = getattr(importlib.import_module(entry.split(":")[0]), "build_parser", None)
    if build is None:
        return []
    for action in build()._actions:  # argparse keeps sub-parsers as one action
        if isinstance(action, argparse._SubParsersAction):
            return list(action.choices)
    return []


def render() -> str:
    scripts = console_scripts()
    missing = [name for name, _ in scripts if name not in SUMMARY]
    if missing:
        raise SystemExit(f"gen_cli_docs: error: add a one-line summary for {', '.join(missing)} to SUMMARY")
    lines = ["# Command-line tools", "", PREAMBLE, "| command | what it does | module |", "| --- | --- | --- |"]
    lines += [f"| `{name}` | {SUMMARY[name]} | `{entry.split(':')[0]}` |" for name, entry in scripts]
    lines += ["", ENVIRONMENT]
    for name, entry in scripts:
        for argv in [[], *([sub] for sub in subcommands(entry))]:
            title = " ".join([name, *argv])
            lines += [f"## `{title}`", "", "```text", help_text(entry, argv).rstrip(), "```", ""]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 when stale")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if DOC.read_text() != text:
            print("gen_cli_docs: docs/cli.md is stale; run python scripts/gen_cli_docs.py", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(text)
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
