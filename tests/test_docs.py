"""docs/cli.md is the CLI's own --help (python -m lac.cli_reference > docs/cli.md): every command, option and
help text."""

from pathlib import Path

from lac.cli import build_parser
from lac.cli_reference import _commands

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
REGENERATE = "regenerate it: python -m lac.cli_reference > docs/cli.md"


def _sections() -> dict[str, str]:
    parts = PAGE.split("\n## `")[1:]
    return {p.split("`", 1)[0]: _squeeze(p) for p in parts}


def _squeeze(text: str) -> str:
    """Text without whitespace: argparse wraps lines, at hyphens too."""
    return "".join(text.split())


def test_every_command_option_and_help_text_is_in_docs_cli_md():
    sections = _sections()
    commands = list(_commands(build_parser()))
    assert len(commands) > 10 and set(sections) == {name for name, _ in commands}, REGENERATE
    for name, parser in commands:
        text = sections[name]
        assert _squeeze(parser.description or "") in text, f"{name}: description; {REGENERATE}"
        for action in parser._actions:
            for flag in action.option_strings:
                assert flag in text, f"{name} {flag}; {REGENERATE}"
            if action.help and action.help != "==SUPPRESS==" and action.option_strings:
                assert _squeeze(action.help.replace("%%", "%")) in text, (
                    f"{name} {action.option_strings}: help; {REGENERATE}"
                )
