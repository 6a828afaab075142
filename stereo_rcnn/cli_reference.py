"""docs/CLI.md, written from the parsers themselves: every subcommand, every flag, its help text.

    python -m stereo_rcnn.cli_reference > docs/CLI.md

``tests/stereo_rcnn/test_cli_reference.py`` fails when the file and the parsers differ, so the
reference cannot fall behind ``--help``.
"""

from __future__ import annotations

import argparse

from stereo_rcnn.cli import SUBCOMMANDS, build_parser

INTRO = """# Command-line reference

`stereo-rcnn COMMAND [FLAGS]`. Every command prints its own `--help`; this page is written from the
same parsers (`python -m stereo_rcnn.cli_reference > docs/CLI.md`) and a test keeps the two equal.
Bad input exits with code 2 and one line on stderr (`stereo-rcnn COMMAND: error: ...`); success is
0. `serve`, `detect`, `evaluate`, `oracle` and `synth` run without torch (the `serve` install);
`train`, `predict --checkpoint`, `export`, `diagnose`, `import-official` need the `train` extra,
`ray-serve` and `predict --ray` the `ray` extra.

| command | what it does |
|---|---|
"""


def subcommand_parser(name: str) -> argparse.ArgumentParser:
    parser = build_parser([name])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def flags_of(name: str) -> set[str]:
    """The long flags of one subcommand (``--help`` aside)."""
    return {o for a in subcommand_parser(name)._actions for o in a.option_strings
            if o.startswith("--") and o != "--help"}


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _flag(action: argparse.Action) -> str:
    names = ", ".join(f"`{o}`" for o in action.option_strings)
    if action.nargs == 0:
        return names
    metavar = action.metavar or (action.dest.upper() if not action.choices else "{" + ",".join(map(str, action.choices)) + "}")
    if isinstance(metavar, tuple):
        metavar = " ".join(metavar)
    suffix = " ..." if action.nargs in ("+", "*") else ""
    return f"{names} `{metavar}{suffix}`"


def reference() -> str:
    out = [INTRO]
    out += [f"| [`{name}`](#{name}) | {_cell(help_text)} |\n" for name, (_, help_text) in SUBCOMMANDS.items()]
    for name, (_, help_text) in SUBCOMMANDS.items():
        p = subcommand_parser(name)
        out.append(f"\n## {name}\n\n{_cell(help_text)}.\n\n")
        out.append("```\n" + " ".join(p.format_usage().split()).replace("usage: ", "") + "\n```\n\n")
        out.append("| flag | meaning |\n|---|---|\n")
        for action in p._actions:
            if not action.option_strings or "--help" in action.option_strings:
                continue
            meaning = _cell(action.help or "")
            if action.required:
                meaning = "**required.** " + meaning
            out.append(f"| {_flag(action)} | {meaning} |\n")
    return "".join(out)


if __name__ == "__main__":
    print(reference(), end="")
