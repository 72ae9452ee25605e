"""docs/cli.md is the CLI's own --help (python -m lac.cli.reference > docs/cli.md): every command, option and
help text."""

import os
import re
from pathlib import Path

from lac.cli.main import build_parser
from lac.cli.reference import _commands

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
REGENERATE = "regenerate it: python -m lac.cli.reference > docs/cli.md"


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


def test_the_docs_site_builds_strictly(tmp_path):
    """mkdocs build --strict: a broken link, a page missing from a link's target or an API page whose object
    is gone fails the build (the docs extra: mkdocs, mkdocs-material, mkdocstrings)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=root,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    api = (tmp_path / "site" / "api" / "config" / "index.html").read_text()
    assert "make_config" in api and "per-environment" in api  # the API reference is the docstrings
    # mkdocstrings renders Markdown, not reST: a Sphinx role in a docstring would reach the reader as raw text
    import re

    raw = [
        f"{page.relative_to(tmp_path / 'site')}: {m.group(0)}"
        for page in (tmp_path / "site").rglob("*.html")
        for m in re.finditer(r":(?:func|meth|mod|class|attr|data|obj|exc):(?:`|&#x60;|<code>)", page.read_text())
    ]
    assert not raw, raw[:10]
    # Google-style sections render as tables, and cross-references as links to the objects' anchors
    runtime = (tmp_path / "site" / "api" / "runtime" / "index.html").read_text()
    assert "Parameters:" in runtime and "Raises:" in runtime and "Returns:" in runtime
    assert 'href="#lac.runtime.policy.Policy"' in runtime  # [`Policy`][lac.runtime.policy.Policy] in load's Returns


def _public_api():
    """The functions of the public API whose docstrings are the reference (docs/api/): lac.load, Policy, the
    configuration, export, training and sweeps."""
    import lac
    from lac.config import Config, make_config, resolve
    from lac.export.artifact import export_policy
    from lac.export.c_export import export_c
    from lac.run.train import restore, train
    from lac.runtime.policy import Policy, load
    from lac.sweep.engine import run_sweep

    return [
        lac.load,
        load,
        Policy.act,
        Policy.predict,
        Policy.reseed,
        make_config,
        resolve,
        Config.from_dict,
        Config.validate,
        export_policy,
        export_c,
        train,
        restore,
        run_sweep,
    ]


# the functions that raise on a user's input (the others take what the ones above have checked)
_RAISES = {
    "load",
    "act",
    "make_config",
    "resolve",
    "from_dict",
    "validate",
    "export_policy",
    "export_c",
    "train",
    "restore",
    "run_sweep",
}


def test_every_public_function_documents_its_arguments_return_and_errors():
    """Args (every parameter by name), Returns (unless it returns None) and Raises (where it refuses input), in
    the Google style mkdocstrings renders as tables."""
    import inspect
    import re

    for f in _public_api():
        doc = inspect.getdoc(f) or ""
        where = f.__qualname__
        sections = re.findall(r"^(Args|Returns|Raises|Attributes):$", doc, re.M)
        params = [p for p in inspect.signature(f).parameters.values() if p.name not in ("self", "cls")]
        if params:
            assert "Args" in sections, f"{where}: no Args section"
            args = doc.split("Args:", 1)[1].split("\n\n", 1)[0]
            for p in params:
                star = "**" if p.kind is p.VAR_KEYWORD else "*" if p.kind is p.VAR_POSITIONAL else ""
                assert re.search(rf"^    {re.escape(star + p.name)}:", args, re.M), f"{where}: {p.name} undocumented"
        if inspect.signature(f).return_annotation not in (None, "None"):
            assert "Returns" in sections, f"{where}: no Returns section"
        if f.__name__ in _RAISES:
            assert "Raises" in sections, f"{where}: no Raises section"


# --- the docs' links, zoo names and tone (issue 39) -------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
ZOO = ROOT / "lac" / "runtime" / "zoo_entries"
# Zoo entries being trained by the queue in docs/sweeps/queue_order.txt (docs/sweeps/harvest.sh --zoo enters the
# spec's [zoo_seed] of each preset, default 0): the docs may name them before their folders land. Empty the set when
# they are in the zoo.
PLANNED: set[str] = set()
LOG = "docs/experiments/log.md"  # the one page where dated history belongs
# Command output kept as printed (lac report's Markdown, with the spec's comments): not prose to rewrite.
PRINTED = ("docs/results/",)
DATED = [
    r"\bthis session\b",
    r"\b(that|next|previous|first|second|third|later) session\b",
    r"\bacross (two )?sessions\b",
    r"\bmachine was not kept\b",
    r"\bwas not kept\b",
    r"\bwere not kept\b",
    r"\blost with (its|their) machine\b",
    r"\bworking period\b",
    r"\b20\d\d-\d\d-\d\d\b",
    r"\b\d\d:\d\d UTC\b",
]
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
ZOO_NAME = re.compile(r"zoo:([A-Za-z0-9][\w.+-]*/[\w+-]+(?:\.[\w+-]+)*)")


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _name(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


def _prose(text: str) -> str:
    """The text without HTML comments (a page's notes to its editors)."""
    return re.sub(r"<!--.*?-->", "", text, flags=re.S)


def test_every_relative_link_in_the_docs_resolves():
    broken = []
    for page in _pages():
        for target in LINK.findall(_prose(page.read_text())):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
                continue  # http(s), mailto and other schemes; an anchor on the same page
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not (path.is_file() or (path.is_dir() and (path / "index.md").is_file())):
                broken.append(f"{_name(page)}: ({target})")
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


# A repository path named in backticks (`docs/families.md`, `benchmarks/update_step.py`), or a top-level
# document named in the text (README.md, DESIGN.md): it must exist. Patterns (*, ?, {a,b}, <run>) are not paths.
CODE_PATH = re.compile(r"`((?:docs|benchmarks|tests|lac|runtime|export|\.ci)/[^`\s]*)`")
TOP_DOC = re.compile(r"(?<![\w/.-])([A-Z][A-Z_]+\.md)\b")


def test_every_repository_path_the_docs_name_exists():
    missing = []
    for page in _pages():
        name = _name(page)
        if name.startswith(PRINTED) or name == "docs/cli.md":
            continue  # output kept as printed
        text = _prose(page.read_text())
        for target in CODE_PATH.findall(text):
            if any(c in target for c in "*?{}<>[]$"):
                continue
            if not (ROOT / target.split("#", 1)[0].split("::", 1)[0].rstrip(".,;:")).exists():  # a test's file
                missing.append(f"{name}: `{target}`")
        for doc in TOP_DOC.findall(text):
            if not ((ROOT / doc).exists() or (page.parent / doc).exists()):
                missing.append(f"{name}: {doc}")
    assert not missing, "paths the docs name that are not in the repository:\n" + "\n".join(missing)


def test_every_zoo_name_in_the_docs_is_an_entry_or_planned():
    entries = {f"zoo:{p.parent.name}/{p.name}" for p in ZOO.glob("*/*") if p.is_dir()}
    assert entries, f"no zoo entries under {ZOO}"
    unknown = []
    for page in _pages():
        for name in ZOO_NAME.findall(page.read_text()):
            if name.isupper():
                continue  # a placeholder: zoo:ENV-TASK/PRESET
            if f"zoo:{name}" not in entries | PLANNED:
                unknown.append(f"{_name(page)}: zoo:{name}")
    assert not unknown, (
        "zoo names that are neither an entry in lac/runtime/zoo_entries/ nor PLANNED:\n"
        + "\n".join(unknown)
        + f"\n(entries: {', '.join(sorted(entries))})"
    )


def test_user_facing_pages_state_results_not_history():
    """A dated status (which session ran what, what was lost with a machine) belongs in the experiment log;
    a user page keeps the result, the command that printed it and at most one status line."""
    found = []
    for page in _pages():
        name = _name(page)
        if name == LOG or name.startswith(PRINTED):
            continue
        for n, line in enumerate(_prose(page.read_text()).splitlines(), 1):
            for pattern in DATED:
                m = re.search(pattern, line, re.I)
                if m:
                    found.append(f"{name}:{n}: {m.group(0)!r} in {line.strip()[:120]!r}")
    assert not found, f"dated history outside {LOG} (move it there):\n" + "\n".join(found)


def test_the_checks_above_can_fail():
    """The patterns find what they are for (a broken link, an unknown zoo name, a dated status)."""
    assert LINK.findall("see [x](gone.md#a) and ![y](img/p.png)") == ["gone.md#a", "img/p.png"]
    assert ZOO_NAME.findall('lac.load("zoo:puzzle-3x3-task1/lac-l"), zoo:<env-task>/<preset>.') == [
        "puzzle-3x3-task1/lac-l"
    ]
    assert "zoo:puzzle-3x3-task1/lac-l" not in PLANNED
    assert CODE_PATH.findall("`docs/experiments.md` has the runs") == ["docs/experiments.md"]
    assert not (ROOT / "docs/experiments.md").exists()
    assert TOP_DOC.findall('(DESIGN.md, "Data") and lac/runtime/zoo_entries/README.md') == ["DESIGN.md"]
    line = "Status, 2026-12-17, third session: the machine was not kept."
    assert {p for p in DATED if re.search(p, line, re.I)} >= {DATED[1], DATED[3], DATED[8]}


def test_lac_train_help_shows_a_sentence_for_every_option():
    """Config documents itself: each field's docstring is its `lac train --help` text, and choice lists come from
    its Literal annotation alone (the error names them)."""
    import dataclasses

    import pytest

    from lac.config import Config, ConfigError, choices, field_help, make_config

    helps, parser = field_help(), build_parser()
    train = next(p for name, p in _commands(parser) if name == "lac train")
    by_dest = {a.dest: a.help or "" for a in train._actions}
    for f in dataclasses.fields(Config):
        text = helps.get(f.name, "")
        assert len(text.split()) >= 3 and text.endswith("."), f"Config.{f.name} has no sentence of help: {text!r}"
        if f.name != "preset":  # --preset has its own option, listing the presets
            assert by_dest[f.name].startswith(text), f.name
    assert choices("critic_loss") == ("categorical", "mse") and choices("steps") == ()
    with pytest.raises(ConfigError, match="critic_loss must be categorical or mse, got 'huber'"):
        make_config("lac-s", critic_loss="huber")
