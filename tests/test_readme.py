"""README.md's command list against the real command line.

Every `fmatch CMD ...` line in the code blocks of README's "Commands" section must name a
command that exists, and every option on it must be one that `fmatch CMD --help` lists; every
command of the CLI must appear in that list. Relative links in README.md and docs/ must exist.
"""
from __future__ import annotations

import os
import re

import pytest

from conftest import REPO, run_cli

OPTION = re.compile(r"(?<![\w/-])(--?[A-Za-z][\w-]*)")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def section(text: str, title: str) -> str:
    """The body of the `## title` section of a markdown text ('' if absent)."""
    m = re.search(rf"^## {re.escape(title)}\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    return m.group(1) if m else ""


def command_lines(markdown: str) -> list[tuple[str, list[str]]]:
    """(command, options) for each `fmatch ...` line in the code blocks of the Commands section;
    a trailing `# comment` is not part of the command."""
    out = []
    for line in section(markdown, "Commands").splitlines():
        if not line.startswith("    fmatch "):  # indented code block
            continue
        words = line.split("#", 1)[0].split()
        out.append((words[1], [w for w in words[2:] if OPTION.fullmatch(w)]))
    return out


def bullet_options(markdown: str) -> list[tuple[str, list[str]]]:
    """(command, options) for each bullet of the Commands section that starts with `CMD`: the
    options quoted in backticks in that bullet."""
    body = section(markdown, "Commands")
    out = []
    for bullet in re.split(r"^- ", body, flags=re.M)[1:]:
        m = re.match(r"`([a-z]+)`", bullet)
        if m:
            quoted = re.findall(r"`(--?[A-Za-z][\w-]*)", bullet)
            out.append((m.group(1), quoted))
    return out


def help_options(command: str) -> set[str] | None:
    """Options `fmatch COMMAND --help` lists, or None when the command does not exist."""
    code, out, _ = run_cli(command, "--help")
    if code != 0:
        return None
    return set(OPTION.findall(out.split("Options:", 1)[-1]))


def subcommands() -> list[str]:
    code, out, _ = run_cli("--help")
    assert code == 0
    body = out.split("Commands:", 1)[1]
    return [ln.split()[0] for ln in body.splitlines() if ln.strip()]


def mismatches(markdown: str) -> list[str]:
    """Every README command or option the CLI does not have, as readable lines."""
    bad, known = [], {}
    for command, options in command_lines(markdown) + bullet_options(markdown):
        if command not in known:
            known[command] = help_options(command)
        if known[command] is None:
            bad.append(f"fmatch {command}: no such command")
            continue
        bad += [f"fmatch {command} {opt}: not in --help" for opt in options if opt not in known[command]]
    return bad


def readme() -> str:
    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as fh:
        return fh.read()


def test_readme_commands_exist_with_their_options():
    lines = command_lines(readme())
    assert len(lines) >= 5, "README's Commands section has no `fmatch ...` code lines"
    assert mismatches(readme()) == []


def test_every_cli_command_is_in_the_readme():
    listed = {command for command, _ in command_lines(readme())}
    assert set(subcommands()) - listed == set()


def test_checker_catches_a_wrong_option_and_command():
    text = ("## Commands\n\n    fmatch match A B -o corr.txt --no-such-option 3   # comment --ignored\n"
            "    fmatch nosuchcommand A\n\n- `train` on the shapes `--split` lists, `--not-an-option`\n\n"
            "## Next\n\n    fmatch match A B --bogus-after-section\n")
    assert mismatches(text) == ["fmatch match --no-such-option: not in --help",
                                "fmatch nosuchcommand: no such command",
                                "fmatch train --not-an-option: not in --help"]
    fixed = text.replace(" --no-such-option 3", " --tta 3").replace(", `--not-an-option`", "")
    assert mismatches(fixed) == ["fmatch nosuchcommand: no such command"]


def markdown_files():
    files = [os.path.join(REPO, name) for name in ("README.md", "BENCHMARKS.md", "CHANGELOG.md")]
    files += [os.path.join(REPO, "models", "README.md")]
    docs = os.path.join(REPO, "docs")
    files += sorted(os.path.join(docs, f) for f in os.listdir(docs) if f.endswith(".md"))
    return [f for f in files if os.path.exists(f)]


def anchors(path: str) -> set[str]:
    """GitHub's anchors of a markdown file's headings."""
    with open(path, encoding="utf-8") as fh:
        heads = [ln.lstrip("#").strip() for ln in fh if re.match(r"#{1,6} ", ln)]
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in heads}


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: os.path.relpath(p, REPO))
def test_relative_links_exist(path):
    """Every relative link names a file of the repository, and a heading of it after '#'."""
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    missing = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        full = os.path.join(os.path.dirname(path), file) if file else path
        if not os.path.exists(full) or (anchor and full.endswith(".md") and anchor not in anchors(full)):
            missing.append(target)
    assert missing == []
