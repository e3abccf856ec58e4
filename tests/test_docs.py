"""The documentation (#30): README.md is a short landing page, every relative link and image in
README.md and docs/*.md resolves, and every documented command line uses only flags its command
has. The commands are read from the ```bash / ```sh / ``` blocks and from inline code that
starts like a command (`clfd train --method`, `python -m clfd.bench.rl --observation state`);
each distinct command's `-h` is run once and its options read from the help text."""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import re
import shlex
import subprocess
import sys
import urllib.parse

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250
SHELL_FENCES = {"", "bash", "sh", "shell", "console"}
# One line per option, so that no help text is wrapped inside a flag (`--demo-\nepisodes`).
WIDE = {"COLUMNS": "10000"}
RUST_BINS = sorted(p.stem for p in ROOT.glob("crates/*/src/bin/*.rs"))


def _name(page: pathlib.Path) -> str:
    return page.relative_to(ROOT).as_posix() if page.is_relative_to(ROOT) else page.name


# ---- Markdown: fences, inline code, links ---------------------------------------------------


def _fences(text: str) -> list[tuple[str, int, int]]:
    """(info string, index of the opening line, index of the closing line) of every fenced
    block; lines are counted from 0."""
    blocks, lines, i = [], text.split("\n"), 0
    while i < len(lines):
        opening = re.match(r"\s*(`{3,}|~{3,})\s*([^\s`]*)", lines[i])
        if not opening:
            i += 1
            continue
        fence, info, start = opening.group(1), opening.group(2).lower(), i
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            i += 1
        blocks.append((info, start, i))
        i += 1
    return blocks


def _fenced_blocks(text: str) -> list[tuple[str, int, str]]:
    """(info string, line number of the block's first line, body) of every fenced block."""
    lines = text.split("\n")
    return [(info, a + 2, "\n".join(lines[a + 1 : b])) for info, a, b in _fences(text)]


def _prose(text: str) -> str:
    """The text with every fenced block blanked out (line numbers kept)."""
    lines = text.split("\n")
    for _, a, b in _fences(text):
        lines[a : b + 1] = [""] * len(lines[a : b + 1])
    return "\n".join(lines)


def _inline_code(text: str) -> list[tuple[int, str]]:
    """(line number, text) of every inline code span outside fenced blocks; a span may wrap
    onto the next line of its paragraph."""
    prose = _prose(text)
    spans = []
    for match in INLINE.finditer(prose):
        if "\n\n" not in match.group(2):
            line = prose.count("\n", 0, match.start()) + 1
            spans.append((line, " ".join(match.group(2).split())))
    return spans


INLINE = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+[\"'][^\"']*[\"'])?\s*\)")
REFERENCE = re.compile(r"^[ \t]{0,3}\[[^\]]+\]:[ \t]*<?(\S+?)>?(?:\s|$)", re.M)
HTML = re.compile(r"<(?:img|a|source)\b[^>]*\b(?:src|href)=[\"']([^\"']+)[\"']", re.I)


def _links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every Markdown link, image, reference definition and HTML
    src/href outside code."""
    prose = _prose(text)
    prose = re.sub(INLINE, lambda m: re.sub(r"[^\n]", "c", m[0]), prose)  # no links in code
    found = []
    for pattern in (LINK, REFERENCE, HTML):
        for match in pattern.finditer(prose):
            found.append((prose.count("\n", 0, match.start()) + 1, match.group(1)))
    return found


# ---- command lines ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Use:
    """One documented command line: where it is, what it runs, the flags it passes."""

    page: str
    line: int
    text: str
    kind: str  # "clfd" (a subcommand), "module" (python -m) or "bin" (a Rust binary)
    target: str  # the subcommand ("" for bare `clfd`), the module or the binary
    flags: tuple[str, ...]

    def where(self) -> str:
        return f"{self.page}:{self.line}: `{self.text}`"


def _logical_lines(body: str, first_line: int) -> list[tuple[int, str]]:
    """A block's lines with backslash continuations joined."""
    out: list[tuple[int, str]] = []
    pending, start = "", first_line
    for n, line in enumerate(body.split("\n"), first_line):
        if not pending:
            start = n
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append((start, pending + line))
        pending = ""
    if pending:
        out.append((start, pending))
    return out


def _tokens(line: str) -> list[str]:
    """Shell words of a line, `# comments` dropped, `&&`, `|` and `;` as their own words."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    try:
        return list(lexer)
    except ValueError:  # an unbalanced quote: a line of prose in a plain ``` block
        return line.split("#")[0].split()


def _flags(words: list[str]) -> tuple[str, ...]:
    flags = []
    for word in words:
        if word == "--":
            break
        if word.startswith("--") and len(word) > 2:
            flags.append(word.split("=", 1)[0])
    return tuple(flags)


def _command(words: list[str]) -> tuple[str, str, tuple[str, ...]] | None:
    """(kind, target, flags) of one simple command, or None when it runs nothing of ours."""
    while words and re.match(r"[A-Za-z_]\w*=", words[0]):  # VAR=value before the command
        words = words[1:]
    if not words:
        return None
    program = words[0]
    if "-m" in words[:-1]:  # python -m, .venv/bin/python -m, torchrun ... -m
        module = words[words.index("-m") + 1]
        rest = words[words.index("-m") + 2 :]
        if module == "clfd.cli":
            return _clfd(rest)
        if module == "clfd" or module.startswith("clfd."):
            return "module", module, _flags(rest)
        return None
    if program == "clfd" or program.endswith("/bin/clfd"):  # not python/clfd in a listing
        return _clfd(words[1:])
    binary = program.rsplit("/", 1)[-1]
    if binary in RUST_BINS and (binary == program or re.search(r"/(release|debug)/", program)):
        return "bin", binary, _flags(words[1:])
    if program == "cargo" and "run" in words and "--bin" in words[:-1] and "--" in words:
        binary = words[words.index("--bin") + 1]
        return "bin", binary, _flags(words[words.index("--") + 1 :])
    return None


def _clfd(rest: list[str]) -> tuple[str, str, tuple[str, ...]]:
    if rest and not rest[0].startswith("-"):
        return "clfd", rest[0], _flags(rest[1:])
    return "clfd", "", _flags(rest)


def _uses_in_line(page: str, line: int, text: str) -> list[Use]:
    uses: list[Use] = []
    simple: list[str] = []
    for word in [*_tokens(text), ";"]:
        if word in ("&&", "||", ";", "|", "&", "(", ")"):
            command = _command(simple)
            if command:
                uses.append(Use(page, line, " ".join(text.split()), *command))
            simple = []
        else:
            simple.append(word)
    return uses


COMMAND_START = re.compile(
    r"(\.venv/bin/)?(clfd [a-z]|python3? -m clfd\b|cargo run |clfd-[a-z-]+ --)"
)


def documented_uses(page: pathlib.Path) -> list[Use]:
    """Every command line of ours on a page: in shell fences, and inline code that starts
    like one."""
    text, name, uses = page.read_text(), _name(page), []
    for info, first, body in _fenced_blocks(text):
        if info in SHELL_FENCES:
            for line, logical in _logical_lines(body, first):
                uses += _uses_in_line(name, line, logical)
    for line, span in _inline_code(text):
        if COMMAND_START.match(span):
            uses += _uses_in_line(name, line, span)
    return uses


def _all_uses() -> list[Use]:
    return [use for page in PAGES for use in documented_uses(page)]


# ---- the commands' own help ------------------------------------------------------------------


def help_options(help_text: str) -> set[str]:
    """The long options a help text lists: in its usage and at the start of its option lines
    (not flags that option descriptions mention)."""
    options: set[str] = set()
    usage, _, body = help_text.partition("\n\n")
    options.update(re.findall(r"--[A-Za-z0-9][\w-]*", usage))
    for line in body.splitlines():
        if re.match(r"\s+-", line):
            invocation = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0]
            options.update(re.findall(r"--[A-Za-z0-9][\w-]*", invocation))
    return options


def _clfd_help(subcommand: str) -> str:
    """`clfd SUBCOMMAND -h`, in process, as test_cli.py's test_every_subcommand_help_renders."""
    import contextlib
    import io

    from clfd.cli import main

    argv = [subcommand, "-h"] if subcommand else ["-h"]
    out = io.StringIO()
    saved = os.environ.get("COLUMNS")
    os.environ.update(WIDE)
    try:
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
            main(argv)
    finally:
        if saved is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = saved
    assert exit_.value.code == 0, f"`clfd {' '.join(argv)}` exited {exit_.value.code}"
    return out.getvalue()


def _module_help(module: str) -> str:
    result = subprocess.run(
        [sys.executable, "-m", module, "-h"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, **WIDE},
        check=False,
    )
    assert result.returncode == 0, (
        f"`python -m {module} -h` exited {result.returncode}: {result.stderr[-2000:]}"
    )
    return result.stdout


def _bin_help(binary: str) -> str:
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    path = target / "release" / binary
    if not path.is_file():
        pytest.skip(f"{path} is not built (cargo build --release -p clfd-sim)")
    result = subprocess.run(
        [str(path), "--help"], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, f"`{binary} --help` exited {result.returncode}"
    return result.stdout


@functools.cache
def _help(kind: str, target: str) -> str:
    if kind == "clfd":
        return _clfd_help(target)
    if kind == "module":
        return _module_help(target)
    return _bin_help(target)


def problems(uses: list[Use], options: set[str], command: str) -> list[str]:
    """One line per documented flag that `command`'s help does not list."""
    return [
        f"{use.where()}: {flag} is not an option of `{command}`"
        for use in uses
        for flag in use.flags
        if flag not in options
    ]


def _label(kind: str, target: str) -> str:
    return {"clfd": f"clfd {target}".strip(), "module": f"python -m {target}"}.get(kind, target)


COMMANDS = sorted({(use.kind, use.target) for use in _all_uses()})


# ---- tests -----------------------------------------------------------------------------------


def test_readme_is_a_landing_page():
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines, at most {README_MAX_LINES}"


def test_readme_links_every_docs_page_and_every_page_links_back():
    readme = {target.split("#")[0] for _, target in _links((ROOT / "README.md").read_text())}
    pages = [page for page in PAGES if page.parent == ROOT / "docs"]
    assert pages, "no docs/*.md"
    missing = [_name(page) for page in pages if _name(page) not in readme]
    assert not missing, f"README.md does not link {missing}"
    for page in pages:
        back = [t for _, t in _links(page.read_text()) if t.split("#")[0] == "../README.md"]
        assert back, f"{_name(page)} has no link back to ../README.md"


def broken_links(page: pathlib.Path) -> list[str]:
    """`page:line: target` of every relative link or image whose file does not exist."""
    broken = []
    for line, target in _links(page.read_text()):
        if target.startswith("#") or re.match(r"[A-Za-z][\w+.-]*:", target):
            continue  # an anchor on the page, or http(s):, mailto:
        path = urllib.parse.unquote(target.split("#", 1)[0].split("?", 1)[0])
        if not (page.parent / path).exists():
            broken.append(f"{_name(page)}:{line}: {target}")
    return broken


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_every_relative_link_and_image_resolves(page):
    broken = broken_links(page)
    assert not broken, "links to nothing:\n" + "\n".join(broken)


@pytest.mark.parametrize(("kind", "target"), COMMANDS, ids=[_label(*c) for c in COMMANDS])
def test_every_documented_flag_exists(kind, target):
    uses = [use for use in _all_uses() if (use.kind, use.target) == (kind, target)]
    options = help_options(_help(kind, target))
    assert options, f"found no options in the help of `{_label(kind, target)}`"
    found = problems(uses, options, _label(kind, target))
    assert not found, "documented flags that do not exist:\n" + "\n".join(found)


def test_the_commands_are_found():
    # The pages document these; if none are found the parser is broken, not the docs.
    labels = {_label(*c) for c in COMMANDS}
    for expected in (
        "clfd train",
        "clfd gen-demos",
        "clfd reproduce",
        "clfd rl",
        "python -m clfd.train",
        "python -m clfd.bench.rl",
        "clfd-gen-demos",
    ):
        assert expected in labels, (expected, sorted(labels))


def test_the_parser_reads_continuations_comments_and_every_form(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "Text with `clfd rl --scenes scripted` inline.\n\n"
        "```bash\n"
        "clfd train --data d --out r \\\n"
        "    --epochs 3   # the paper's: --not-a-flag\n"
        "# clfd train --commented-out\n"
        "CLFD_ISA=avx2 .venv/bin/clfd gen-demos --check d && python -m clfd.bench.rl --seeds 3\n"
        "torchrun --nproc-per-node 2 -m clfd.train --lr 1e-4\n"
        "cargo run --release -p clfd-sim --bin clfd-gen-demos -- --out d --demos 2\n"
        "```\n\n"
        "```python\n"
        "clfd train --ignored\n"
        "```\n"
    )
    uses = [(u.line, u.kind, u.target, u.flags) for u in documented_uses(page)]
    assert uses == [
        (4, "clfd", "train", ("--data", "--out", "--epochs")),
        (7, "clfd", "gen-demos", ("--check",)),
        (7, "module", "clfd.bench.rl", ("--seeds",)),
        (8, "module", "clfd.train", ("--lr",)),
        (9, "bin", "clfd-gen-demos", ("--out", "--demos")),
        (1, "clfd", "rl", ("--scenes",)),
    ], uses


def test_a_documented_flag_that_does_not_exist_fails_naming_page_command_and_flag(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("```bash\nclfd train --data d --no-such-flag 3\n```\n")
    uses = documented_uses(page)
    found = problems(uses, help_options(_help("clfd", "train")), "clfd train")
    assert len(found) == 1, found
    assert "page.md:2" in found[0] and "`clfd train --data d --no-such-flag 3`" in found[0]
    assert "--no-such-flag is not an option of `clfd train`" in found[0]


def test_the_link_check_reads_links_images_and_references_but_not_code(tmp_path):
    (tmp_path / "here.png").write_bytes(b"")
    page = tmp_path / "page.md"
    page.write_text(
        "![ok](here.png) [ok](here.png#part) [web](https://example.org/x) [top](#a)\n"
        "[gone](gone.md#x) and ![gone](img/gone.png)\n\n"
        "`[in code](not-checked.md)`\n\n"
        "```\n[in a block](not-checked.md)\n```\n\n"
        "[ref]: missing/ref.md\n"
    )
    assert broken_links(page) == [
        "page.md:2: gone.md#x",
        "page.md:2: img/gone.png",
        "page.md:10: missing/ref.md",
    ]


def test_help_options_reads_argparse_help_and_the_rust_binaries_usage():
    argparse_help = (
        "usage: x [-h] [--out OUT] [--png | --no-png]\n\n"
        "options:\n"
        "  -h, --help       show this help message and exit\n"
        "  --out OUT        where; not --mentioned-only\n"
        "  --png, --no-png  PNG\n"
    )
    assert help_options(argparse_help) == {"--help", "--out", "--png", "--no-png"}
    rust = (
        "usage: clfd-gen-demos --out DIR [--demos 150] [--png]\n       clfd-gen-demos --check DIR\n"
    )
    assert help_options(rust) == {"--out", "--demos", "--png", "--check"}
