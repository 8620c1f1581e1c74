"""The commands, make targets and Python imports that README.md and docs/*.md show work as written.

Shell blocks are the fenced blocks tagged ``bash``, ``sh``, ``shell`` or ``console``, or not
tagged at all. In them:

- every ``decafsim ...`` line (also ``.venv/bin/decafsim ...`` and ``$ decafsim ...``) must be
  accepted by :func:`decafsim.cli.build_parser`. The test only parses the line; no command runs.
  A usage synopsis such as ``decafsim stiffness [--head H --skull S] [--device cpu|cuda]`` is
  parsed once without its optional groups and once with all of them, once per alternative. An
  all-caps placeholder (``DIR``, ``N``) stands for the value in :data:`PLACEHOLDERS`;
- every ``python -m decafsim...`` line must name a module with a ``main``;
- every ``make X`` target must exist in the Makefile.

Inline code such as ``decafsim tune sweep / fit`` must name an existing command and
sub-command, and each ``python script.py`` an existing file. Every ``python`` block must compile,
and each ``from decafsim... import name`` and ``import decafsim.x`` (with the ``decafsim.x.y``
attributes the block then uses) must resolve.
"""

import argparse
import ast
import contextlib
import importlib
import io
import re
import shlex
from pathlib import Path
from typing import NamedTuple

import pytest

from decafsim import cli
from decafsim.errors import MissingDependencyError

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGS = {"", "bash", "sh", "shell", "console"}

PLACEHOLDERS = {
    "DIR": "out", "N": "4", "S": "0", "F": "30", "R": "224", "K": "2", "B": "4", "M": "0.025", "H": "head.obj",
    "ADDRESS": "auto", "SCENE": "examples/poke_cheek.yaml", "OBS.npz": "poke-out/poke_cheek_frames.npz",
}
"""The value each placeholder of a documented synopsis stands for (valid for every option that uses it)."""

_PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.[a-z0-9]+)?$")
_FENCE = re.compile(r"^\s*(`{3,}|~{3,})\s*([\w+-]*)")
_INLINE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")


class Block(NamedTuple):
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    lines: list


class Command(NamedTuple):
    where: str  # "docs/x.md:12"
    text: str


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name}:{line}"


def fenced_blocks(path: Path) -> list:
    """The fenced code blocks of a Markdown file."""
    blocks, fence = [], None
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        m = _FENCE.match(line)
        if fence is None:
            if m:
                fence = (m.group(1), Block(path, number, m.group(2).lower(), []))
        elif m and m.group(1)[0] == fence[0][0] and len(m.group(1)) >= len(fence[0]) and not m.group(2):
            blocks.append(fence[1])
            fence = None
        else:
            fence[1].lines.append(line)
    assert fence is None, f"{path.name}:{fence[1].line}: code block never closed"
    return blocks


def prose(path: Path) -> list:
    """(line number, text) of the lines outside fenced blocks."""
    inside = set()
    for b in fenced_blocks(path):
        inside.update(range(b.line, b.line + len(b.lines) + 2))
    return [(n, line) for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if n not in inside]


def shell_lines(block: Block) -> list:
    """The command lines of a shell block -> [Command]. With ``$ `` prompts, only the prompted lines
    count (the rest is output). A line ending in a backslash, or an indented line starting with
    ``-`` or ``[`` (a synopsis that goes on), continues the one before."""
    prompted = any(line.lstrip().startswith("$ ") for line in block.lines)
    commands, current, follows = [], None, False
    for i, line in enumerate(block.lines):
        text = line.strip()
        if prompted and not follows:
            if not text.startswith("$ "):
                current = None
                continue
            text = text[2:].strip()
        continues = follows or (line[:1].isspace() and text[:1] in ("-", "[") and not prompted)
        follows = text.endswith("\\")
        text = text.rstrip("\\").strip()
        if current is not None and continues:
            current[1] = f"{current[1]} {text}"
        elif text:
            current = [_where(block.path, block.line + 1 + i), text]
            commands.append(current)
        else:
            current = None
    return [Command(*c) for c in commands]


def doc_shell_commands() -> list:
    return [c for path in DOCS for b in fenced_blocks(path) if b.lang in SHELL_LANGS for c in shell_lines(b)]


def _program(token: str) -> str:
    return token.rsplit("/", 1)[-1]


def _tokens(text: str) -> list:
    return shlex.split(text, comments=True)


def _words(text: str) -> list:
    """Whitespace-split words (safe on any line, unlike shlex on prose with an apostrophe)."""
    return text.split()


def _is_message(text: str) -> bool:
    """Whether a line is output such as ``decafsim dataset-check: error: ...``, not a command."""
    return re.match(r"^\S*decafsim(\s+[\w-]+)?:(\s|$)", text) is not None


DECAFSIM_COMMANDS = [c for c in doc_shell_commands()
                     if _words(c.text) and _program(_words(c.text)[0]) == "decafsim" and not _is_message(c.text)]
MODULE_COMMANDS = [c for c in doc_shell_commands()
                   if _words(c.text)[:2] in (["python", "-m"], ["python3", "-m"]) and len(_words(c.text)) > 2
                   and _words(c.text)[2].startswith("decafsim")]
PYTHON_BLOCKS = [b for path in DOCS for b in fenced_blocks(path) if b.lang in ("python", "py")]


# ---------------------------------------------------------------------------------- synopsis expansion
def _synopsis(tokens: list) -> list:
    """Tokens -> items: ("word", [alternatives]) or ("group", [[items] per alternative]); stops at a pipe."""
    stack = [[[]]]
    for token in tokens:
        while token.startswith("["):
            stack.append([[]])
            token = token[1:]
        closes = 0
        while token.endswith("]"):
            closes += 1
            token = token[:-1]
        if token == "|":
            if len(stack) == 1:  # a shell pipe: the command ends here
                break
            stack[-1].append([])
        elif token and token != "...":
            stack[-1][-1].append(("word", token.removesuffix("...").split("|")))
        for _ in range(closes):
            if len(stack) == 1:
                raise ValueError("a ']' without its '['")
            group = stack.pop()
            stack[-1][-1].append(("group", group))
    if len(stack) != 1:
        raise ValueError("a '[' without its ']'")
    return stack[0][0]


def _width(items: list) -> int:
    width = 1
    for kind, value in items:
        width = max(width, len(value))
        if kind == "group":
            width = max(width, *(_width(alt) for alt in value))
    return width


def _render(items: list, k: int, optional: bool) -> list:
    out = []
    for kind, value in items:
        if kind == "word":
            out.append(value[min(k, len(value) - 1)])
        elif optional:
            out += _render(value[min(k, len(value) - 1)], k, optional)
    return out


def variants(text: str) -> list:
    """The argument lists (after the program name) a documented line stands for, placeholders replaced."""
    items = _synopsis(_tokens(text)[1:])
    argvs = [_render(items, 0, False)] + [_render(items, k, True) for k in range(_width(items))]
    unique = []
    for argv in argvs:
        argv = [PLACEHOLDERS.get(t, t) for t in argv]
        unknown = [t for t in argv if _PLACEHOLDER.match(t)]
        assert not unknown, f"placeholder(s) {unknown} in `{text}`: add them to PLACEHOLDERS"
        if argv not in unique:
            unique.append(argv)
    return unique


def test_synopsis_expansion_covers_each_group_and_alternative():
    """Expand a synopsis into its shortest form and one full form per alternative."""
    got = variants("decafsim generate --out DIR [--workers K | --ray ADDRESS] [--device cpu|cuda] [--usd]")
    assert got == [["generate", "--out", "out"],
                   ["generate", "--out", "out", "--workers", "2", "--device", "cpu", "--usd"],
                   ["generate", "--out", "out", "--ray", "auto", "--device", "cuda", "--usd"]], got
    assert variants("decafsim info | head") == [["info"]]
    assert _is_message("decafsim dataset-check: error: DIR/manifest.json: unreadable") and not _is_message("decafsim info")
    with pytest.raises(ValueError):
        _synopsis(["--a", "[--b"])


def test_shell_lines_join_synopsis_and_skip_console_output(tmp_path):
    """Join continued synopsis lines, and read only the prompted lines of a console transcript."""
    doc = tmp_path / "x.md"
    doc.write_text("```\ndecafsim stiffness [--exponent B]\n                   --out map.npz\n"
                   "decafsim info   # c\n```\n```console\n$ decafsim info\ndecafsim 0.1.0\n$ make \\\n  test\n```\n")
    blocks = fenced_blocks(doc)
    texts = [c.text for b in blocks for c in shell_lines(b)]
    assert texts == ["decafsim stiffness [--exponent B] --out map.npz", "decafsim info   # c", "decafsim info",
                     "make test"], texts


# ---------------------------------------------------------------------------------- decafsim command lines
@pytest.fixture(scope="module")
def parser():
    return cli.build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _parse(parser, argv, where):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            return parser.parse_args(argv)
        except SystemExit:
            pass
    message = err.getvalue().strip().splitlines()
    pytest.fail(f"{where}: `decafsim {shlex.join(argv)}` is rejected: {message[-1] if message else 'exit'}")


def test_the_docs_show_every_command():
    """Find at least one documented command line for each command, and for each sub-command of tune."""
    shown = {tuple(_words(c.text)[1:3]) for c in DECAFSIM_COMMANDS}
    first = {s[0] for s in shown if s}
    missing = [name for name in cli.COMMANDS if name not in first]
    assert not missing, f"no command line in README.md / docs/*.md shows: {missing}"
    for name, sub in _subcommands(cli.build_parser()).items():
        missing = [s for s in _subcommands(sub) if (name, s) not in shown]
        assert not missing, f"no command line in README.md / docs/*.md shows `decafsim {name}` {missing}"


@pytest.mark.parametrize("command", DECAFSIM_COMMANDS, ids=[c.where for c in DECAFSIM_COMMANDS])
def test_documented_command_line_parses(parser, command):
    """Parse each documented decafsim line (each synopsis variant) with the CLI's own parser."""
    for argv in variants(command.text):
        args = _parse(parser, argv, command.where)
        assert args.command in cli.COMMANDS and callable(getattr(args, "_run", None)), f"{command.where}: {argv}"
        quiet = _parse(parser, [*argv, "--quiet"], command.where)
        assert quiet.quiet is True, f"{command.where}: --quiet after `decafsim {shlex.join(argv)}` not taken"
        for token in argv:
            if token.startswith("examples/"):
                assert (ROOT / token).exists(), f"{command.where}: {token} does not exist"


@pytest.mark.parametrize("command", MODULE_COMMANDS, ids=[c.where for c in MODULE_COMMANDS])
def test_documented_python_module_has_main(command):
    """Find a ``main`` in each module a documented ``python -m decafsim...`` line runs."""
    name = _tokens(command.text)[2]
    module = importlib.import_module(name)
    assert callable(getattr(module, "main", None)), f"{command.where}: {name} has no main()"


def test_inline_mentions_name_existing_commands(parser):
    """Resolve each ``decafsim X`` (and ``decafsim X Y / Z``) of inline code to a command and sub-command."""
    commands = _subcommands(parser)
    seen, wrong = 0, []
    for path in DOCS:
        for number, line in prose(path):
            for span in _INLINE.findall(line):
                words = span.split()
                if len(words) < 2 or _program(words[0]) != "decafsim" or words[1].startswith("-"):
                    continue
                seen += 1
                where = _where(path, number)
                if words[1] not in commands:
                    wrong.append(f"{where}: `{span}`: no command {words[1]!r}")
                    continue
                subs = _subcommands(commands[words[1]])
                for word in words[2:]:
                    if not subs or word.startswith("-") or not re.fullmatch(r"[a-z][a-z-]*", word):
                        break
                    if word not in subs:
                        wrong.append(f"{where}: `{span}`: `decafsim {words[1]}` has no sub-command {word!r}")
    assert seen > 5, f"only {seen} inline decafsim mentions found: is the extraction broken?"
    assert not wrong, "\n".join(wrong)


def test_documented_python_scripts_exist():
    """Find the file of each ``python path/to/script.py`` line of the docs (blocks and inline code)."""
    lines = [(c.where, c.text) for c in doc_shell_commands()]
    lines += [(_where(path, n), span) for path in DOCS for n, line in prose(path) for span in _INLINE.findall(line)]
    scripts = [(where, _words(text)[1]) for where, text in lines
               if _words(text)[:1] in (["python"], ["python3"]) and len(_words(text)) > 1 and _words(text)[1].endswith(".py")]
    assert scripts, "no `python script.py` line found: is the extraction broken?"
    missing = [f"{where}: {script}" for where, script in scripts if not (ROOT / script).is_file()]
    assert not missing, "no such script:\n" + "\n".join(missing)


# ---------------------------------------------------------------------------------- make targets
def _make_targets() -> set:
    text = (ROOT / "Makefile").read_text()
    return {t for m in re.finditer(r"^([A-Za-z0-9_.%/-]+(?:\s+[A-Za-z0-9_.%/-]+)*)\s*:(?![=:])", text, re.MULTILINE)
            for t in m.group(1).split()}


def test_make_targets_named_in_the_docs_exist():
    """Find each ``make X`` of README.md and docs/*.md (blocks and inline code) among the Makefile's targets."""
    named = []
    for path in DOCS:
        for b in fenced_blocks(path):
            if b.lang in SHELL_LANGS:
                named += [(c.where, _tokens(c.text)[1]) for c in shell_lines(b) if _words(c.text)[:1] == ["make"]]
        for number, line in prose(path):
            named += [(_where(path, number), w.split()[1]) for w in _INLINE.findall(line)
                      if w.split()[0] == "make" and len(w.split()) > 1]
    assert {"demo", "test"} <= {t for _, t in named}, f"README's `make demo` / `make test` not found in {named}"
    targets = _make_targets()
    missing = [f"{where}: make {t}" for where, t in named if t not in targets]
    assert not missing, f"no such Makefile target (targets: {sorted(targets)}):\n" + "\n".join(missing)


# ---------------------------------------------------------------------------------- python snippets
def _dotted(node) -> str | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    return ".".join([node.id, *reversed(parts)]) if isinstance(node, ast.Name) else None


def _resolve(dotted: str):
    """Import the longest module prefix of ``dotted`` and get the rest as attributes (or submodules)."""
    parts = dotted.split(".")
    obj = importlib.import_module(parts[0])
    for k, part in enumerate(parts[1:], 2):
        if hasattr(obj, part):
            obj = getattr(obj, part)
            continue
        module = ".".join(parts[:k])
        try:
            obj = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:  # the module exists, an import inside it fails: say which
                raise
            raise AttributeError(f"{'.'.join(parts[:k - 1])} has no {part!r}") from None
    return obj


def _snippet_names(tree: ast.AST) -> list:
    """The decafsim names a snippet imports or uses through ``import decafsim.x``."""
    names, imported = [], False
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "decafsim":
            names += [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "decafsim":
                    names.append(a.name)
                    imported = imported or a.asname is None
    if imported:  # attribute chains decafsim.x.y of `import decafsim.x`
        chains = {_dotted(n) for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        longest = [c for c in chains if c and c.startswith("decafsim.")
                   and not any(o != c and o.startswith(c + ".") for o in chains if o)]
        names += sorted(longest)
    return names


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=[_where(b.path, b.line) for b in PYTHON_BLOCKS])
def test_python_snippet_compiles_and_its_imports_resolve(block):
    """Compile each python block and resolve every decafsim name it imports (nothing else of it runs)."""
    where = _where(block.path, block.line)
    try:
        tree = ast.parse("\n".join(block.lines), filename=where)
    except SyntaxError as exc:
        pytest.fail(f"{where}: the python block does not compile: line {block.line + (exc.lineno or 0)}: {exc.msg}")
    names = _snippet_names(tree)
    bad = []
    for name in names:
        try:
            _resolve(name)
        except MissingDependencyError as exc:
            pytest.skip(f"{where}: {name} needs an optional extra: {exc}")
        except (ImportError, AttributeError) as exc:
            bad.append(f"{name}: {exc}")
    assert not bad, f"{where}: " + "; ".join(bad)


def test_snippet_check_catches_a_wrong_import():
    """Report a misspelt name and a missing module, so the snippet check can fail."""
    names = _snippet_names(ast.parse("from decafsim.errors import SceneEror\nimport decafsim.stiffness\n"
                                     "decafsim.stiffness.ssd_stifness(1)\n"))
    assert names == ["decafsim.errors.SceneEror", "decafsim.stiffness", "decafsim.stiffness.ssd_stifness"], names
    for name in ("decafsim.errors.SceneEror", "decafsim.stiffness.ssd_stifness", "decafsim.no_such_module.x"):
        with pytest.raises((ImportError, AttributeError)):
            _resolve(name)
    assert _resolve("decafsim.errors.SceneError").__name__ == "SceneError"
    assert _resolve("decafsim.stiffness").__name__ == "decafsim.stiffness"


def test_a_wrong_command_line_is_reported(parser):
    """Fail on a misspelt option, a missing sub-command and a bad choice, naming where the line is."""
    for argv in (["tune", "fit", "s.yaml", "--observd", "o.npz", "--out", "d"], ["tune"], ["stiffness", "--out", "m.npz",
                                                                                              "--device", "gpu"]):
        with pytest.raises(pytest.fail.Exception, match=r"README.md:1: `decafsim .*` is rejected: .*error"):
            _parse(parser, argv, "README.md:1")
