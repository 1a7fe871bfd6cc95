"""The manual's commands run as written: every shell command in a fenced block of README.md or docs/*.md
that names `make`, `labelgen` or `trainer` (also under `torchrun -m`) names a Makefile target and
variable, or a subcommand and only options that subcommand defines (read from the click groups, no
subprocess). Also: the README stays at most 250 lines and every relative link of the manual resolves.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

from labelgen.cli import main as labelgen_main
from trainer.cli import main as trainer_main

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = {"labelgen": labelgen_main, "trainer": trainer_main}
MAX_README_LINES = 250

FENCE = re.compile(r"^```\s*(\S*)\s*$")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
SHELL_OPERATORS = {"&&", "||", ";", "|", "&"}


def fenced_blocks(text: str) -> list[tuple[str, list[str]]]:
    """(language, lines) of every fenced code block, in order."""
    blocks, language, lines = [], None, []
    for line in text.splitlines():
        match = FENCE.match(line)
        if match and language is None:
            language, lines = match.group(1), []
        elif match and not match.group(1):
            blocks.append((language, lines))
            language = None
        elif language is not None:
            lines.append(line)
    return blocks


def prose(text: str) -> str:
    """The text outside fenced code blocks."""
    inside, kept = False, []
    for line in text.splitlines():
        if FENCE.match(line):
            inside = not inside
        elif not inside:
            kept.append(line)
    return "\n".join(kept)


def shell_commands(text: str) -> list[str]:
    """Commands of the sh/bash blocks (every line, backslash continuations joined) and console blocks
    (lines after a '$ ' prompt)."""
    commands = []
    for language, lines in fenced_blocks(text):
        if language in ("sh", "bash", "shell"):
            joined = "\n".join(lines).replace("\\\n", " ")
            commands += [line for line in joined.splitlines() if line.strip() and not line.lstrip().startswith("#")]
        elif language == "console":
            commands += [line[2:] for line in lines if line.startswith("$ ")]
    return commands


def simple_commands(command: str) -> list[list[str]]:
    """A shell line's simple commands as word lists (split at && || ; | &), comments and leading variable
    assignments dropped."""
    lexer = shlex.shlex(command, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    words, current = [], []
    for token in lexer:
        if token in SHELL_OPERATORS:
            words.append(current)
            current = []
        else:
            current.append(token)
    words.append(current)
    out = []
    for simple in words:
        while simple and ASSIGNMENT.match(simple[0]):
            simple = simple[1:]
        if simple:
            out.append(simple)
    return out


def makefile() -> tuple[set[str], set[str]]:
    """The Makefile's targets and variables."""
    targets, variables = set(), set()
    for line in (ROOT / "Makefile").read_text().splitlines():
        if line.startswith(("\t", "#")) or not line.strip():
            continue
        if match := re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*[?:+]?=", line):
            variables.add(match.group(1))
        elif match := re.match(r"^([^:=#]+?)\s*:(?!=)", line):
            targets.update(match.group(1).split())
    return targets, variables


def check_make(args: list[str]) -> list[str]:
    """Problems of `make ARGS`: unknown targets, assignments to variables the Makefile does not define."""
    targets, variables = makefile()
    problems = []
    for arg in args:
        if arg.startswith("-"):
            continue
        if "=" in arg:
            name = arg.split("=", 1)[0]
            if name not in variables:
                problems.append(f"make: the Makefile defines no variable {name}")
        elif arg not in targets:
            problems.append(f"make: no target {arg!r}")
    return problems


def _options(command: click.Command) -> dict[str, click.Option]:
    options = {name: p for p in command.params if isinstance(p, click.Option) for name in (*p.opts, *p.secondary_opts)}
    for name in command.context_settings.get("help_option_names", ["--help"]):
        options[name] = click.Option([name], is_flag=True)
    return options


def _consume_option(command: click.Command, where: str, args: list[str], i: int, problems: list[str]) -> int:
    """Check the option at args[i] (and its values); returns the index after them."""
    word = args[i]
    name, eq, inline = word.partition("=") if word.startswith("--") else (word, "", "")
    options = _options(command)
    if name not in options:
        bundled = re.fullmatch(r"-([A-Za-z]{2,})", name)
        flags = [options.get(f"-{c}") for c in bundled.group(1)] if bundled else [None]
        if not all(f is not None and (f.is_flag or f.count) for f in flags):
            problems.append(f"{where}: no option {name}")
        return i + 1
    option = options[name]
    if option.is_flag or option.count:
        if eq:
            problems.append(f"{where}: {name} takes no value")
        return i + 1
    count = max(option.nargs, 1)
    values = [inline] if eq else args[i + 1 : i + 1 + count]
    if len(values) < count:
        problems.append(f"{where}: {name} needs a value")
    if isinstance(option.type, click.Choice):
        choices = {c if option.type.case_sensitive else c.lower() for c in option.type.choices}
        for value in values:
            if (value if option.type.case_sensitive else value.lower()) not in choices:
                problems.append(f"{where}: {name} {value!r} is not one of {sorted(choices)}")
    return i + 1 + (0 if eq else count)


def check_cli(program: str, args: list[str]) -> list[str]:
    """Problems of `PROGRAM ARGS`: an unknown subcommand, an option the subcommand does not define, a value
    outside an option's choices. Positional words and placeholders (FILE, ...) are not checked."""
    command, where, problems, i = PROGRAMS[program], program, [], 0
    while isinstance(command, click.Group):
        while i < len(args) and args[i].startswith("-"):
            i = _consume_option(command, where, args, i, problems)
        if i == len(args):
            return problems
        sub = command.commands.get(args[i])
        if sub is None:
            return [*problems, f"{where}: no subcommand {args[i]!r} (has {', '.join(sorted(command.commands))})"]
        command, where, i = sub, f"{where} {args[i]}", i + 1
    while i < len(args) and args[i] != "--":
        if args[i].startswith("-") and args[i] != "-":
            i = _consume_option(command, where, args, i, problems)
        else:
            i += 1
    return problems


def check_command(words: list[str]) -> list[str] | None:
    """Problems of one simple command; None when it runs none of make, labelgen and trainer."""
    program = Path(words[0]).name
    if program == "make":
        return check_make(words[1:])
    if program in PROGRAMS:
        return check_cli(program, words[1:])
    if program == "torchrun" and "-m" in words:
        at = words.index("-m")
        module = words[at + 1] if at + 1 < len(words) else ""
        if module.removesuffix(".cli") in PROGRAMS:
            return check_cli(module.removesuffix(".cli"), words[at + 2 :])
    return None


def checked_commands(page: Path) -> list[tuple[str, list[str]]]:
    """(command line, problems) of every checkable command on the page."""
    out = []
    for line in shell_commands(page.read_text()):
        for words in simple_commands(line):
            problems = check_command(words)
            if problems is not None:
                out.append((shlex.join(words), problems))
    return out


def test_readme_is_at_most_250_lines():
    lines = len(README.read_text().splitlines())
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines; the rest belongs in docs/"


def test_readme_shows_both_setup_commands_and_a_block_per_program():
    commands = [words for line in shell_commands(README.read_text()) for words in simple_commands(line)]
    assert ["make", "demo"] in commands and ["make", "test"] in commands
    for program in PROGRAMS:
        assert any(Path(words[0]).name == program for words in commands), program


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_command_names_real_targets_subcommands_and_options(page: Path):
    checked = checked_commands(page)
    if page == README:
        assert len(checked) >= 20, "the README's commands were not found: is the block language sh or console?"
    problems = [f"{line}\n    {problem}" for line, found in checked for problem in found]
    assert not problems, f"{page.name}:\n" + "\n".join(problems)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("labelgen kitti --seq 00 --made-up-option 3", "labelgen kitti: no option --made-up-option"),
        ("labelgen kittty --seq 00", "labelgen: no subcommand 'kittty'"),
        ("labelgen kitti --icp sometimes", "labelgen kitti: --icp 'sometimes' is not one of"),
        ("labelgen verify labels -vx", "labelgen verify: no option -vx"),
        ("cd x && trainer train --config demo --step 3", "trainer train: no option --step"),
        ("torchrun --nproc_per_node 2 -m trainer.cli train --epoch 3", "trainer train: no option --epoch"),
        ("make demo tests", "make: no target 'tests'"),
        ("make train LABEL=labels/x", "make: the Makefile defines no variable LABEL"),
    ],
)
def test_the_check_finds_a_made_up_command(line: str, expected: str):
    problems = [p for words in simple_commands(line) for p in check_command(words) or []]
    assert any(p.startswith(expected) for p in problems), problems


def test_the_check_passes_real_commands():
    for line in [
        "labelgen kitti --seq 00 -j 2 --icp=always -vv",
        ".venv/bin/labelgen synth --out x --no-imu-noise --grey",
        "labelgen --version",
        "trainer eval --ckpt A=a.pt --labels l --seq 09 --out o --robustness -q",
        "make train LABELS=labels/euroc SEQ=MH_01_easy",
    ]:
        assert [check_command(words) for words in simple_commands(line)] == [[]], line


def links(page: Path) -> list[str]:
    """Relative link targets of the page's prose (no URLs, no in-page anchors), without their anchors."""
    targets = [m.group(1) for m in LINK.finditer(prose(page.read_text()))]
    return [t.split("#", 1)[0] for t in targets if not re.match(r"^[a-z]+:", t) and not t.startswith("#")]


def test_the_readme_links_every_docs_page_and_every_link_exists():
    linked = links(README)
    missing = [t for t in linked if not (ROOT / t).exists()]
    assert not missing, f"README.md links to missing files: {missing}"
    pages = {p.relative_to(ROOT).as_posix() for p in PAGES[1:]}
    assert pages, "docs/ has no pages"
    assert pages <= {Path(t).as_posix() for t in linked}, f"docs pages the README does not link: {pages - set(linked)}"


@pytest.mark.parametrize("page", PAGES[1:], ids=lambda p: p.name)
def test_docs_relative_links_resolve(page: Path):
    missing = [t for t in links(page) if not (page.parent / t).exists()]
    assert not missing, f"{page.name} links to missing files: {missing}"
