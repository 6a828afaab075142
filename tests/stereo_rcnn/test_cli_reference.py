"""docs/CLI.md against the parsers, both ways: every subcommand and flag of ``--help`` is in the
reference (it is written from them), and every flag the docs show on a ``stereo-rcnn COMMAND`` line
exists for that command."""

from __future__ import annotations

import re

from stereo_rcnn.cli import SUBCOMMANDS
from stereo_rcnn.cli_reference import flags_of, reference
from tests.support import REPO

DOCS = [REPO / "README.md", REPO / "service" / "models" / "MODEL_CARD.md", REPO / "checkpoints" / "README.md",
        *sorted((REPO / "docs").glob("*.md"))]
_COMMAND = re.compile(r"stereo-rcnn\s+(" + "|".join(sorted(map(re.escape, SUBCOMMANDS), key=len, reverse=True)) + r")\b")
_FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def test_the_reference_is_what_the_parsers_say() -> None:
    assert (REPO / "docs" / "CLI.md").read_text() == reference(), \
        "docs/CLI.md differs from the parsers: python -m stereo_rcnn.cli_reference > docs/CLI.md"
    text = (REPO / "docs" / "CLI.md").read_text()
    for name in SUBCOMMANDS:
        section = text.split(f"\n## {name}\n", 1)[1].split("\n## ", 1)[0]
        for flag in flags_of(name):
            assert f"`{flag}`" in section, (name, flag)


def _command_lines(path):
    """(line number, command, the text of its command line) for each ``stereo-rcnn COMMAND`` in a file,
    with backslash-continued lines joined."""
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        start, text = i, lines[i]
        while text.rstrip().endswith("\\") and i + 1 < len(lines):
            i += 1
            text = text.rstrip()[:-1] + " " + lines[i]
        for m in _COMMAND.finditer(text):
            # the command's own flags: up to the next command, pipe or sentence end in prose
            rest = re.split(r"stereo-rcnn\s|\||;|&&|`\s", text[m.end():], maxsplit=1)[0]
            yield start + 1, m.group(1), rest
        i += 1


def test_every_flag_the_docs_name_exists() -> None:
    wrong = []
    for path in DOCS:
        for lineno, command, rest in _command_lines(path):
            known = flags_of(command)
            wrong += [f"{path.relative_to(REPO)}:{lineno}: stereo-rcnn {command} {flag}"
                      for flag in _FLAG.findall(rest) if flag not in known]
    assert not wrong, "flags the docs name that the command does not have:\n" + "\n".join(wrong)
