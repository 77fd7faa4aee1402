"""The `m03` command line: a thin dispatcher over subcommands that each package registers.

Subcommands are found through the ``m03.commands`` entry-point group (see pyproject.toml), so the
plant, the emulator and the controller each own their commands and no package imports another's.
Each entry point names a function ``main(argv: list[str]) -> int`` whose docstring opens with
````m03 NAME``: one-line description`` — what ``m03 --help`` lists. The descriptions are read from
the source (``ast``), not by importing the commands, so ``m03 --help`` stays instant and works
even when one command's dependencies are broken.
"""
from __future__ import annotations

import ast
import functools
import importlib.util
import sys
from importlib.metadata import entry_points


@functools.cache          # (the installed commands, looked up once per process)
def _commands() -> dict:
    return {ep.name: ep for ep in entry_points(group="m03.commands")}


def describe(ep) -> str:
    """The one-line description of command `ep`: the first line of its function's docstring,
    without the ````m03 NAME``:`` prefix; "" when the source or the docstring is missing."""
    try:
        spec = importlib.util.find_spec(ep.module)
        # (the loader's source: a module may be loaded from a compiled build)
        text = spec.loader.get_source(ep.module) if hasattr(spec.loader, "get_source") else None
        if text is None:
            with open(spec.origin, encoding="utf-8") as fh:
                text = fh.read()
        tree = ast.parse(text)
    except (ImportError, AttributeError, TypeError, OSError, SyntaxError, ValueError):
        return ""
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == ep.attr:
            line = (ast.get_docstring(node) or "").strip().split("\n")[0]
            if line.startswith(f"``m03 {ep.name}") and "``:" in line:   # ``m03 NAME [ARGS]``: ...
                line = line.split("``:", 1)[1].strip()
            return line
    return ""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: m03 <command> [options]\n\ncommands:")
        width = max((len(n) for n in commands), default=0)
        for name in sorted(commands):
            print(f"  {name:<{width}}  {describe(commands[name])}".rstrip())
        print("\n`m03 <command> --help` for a command's options.")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"m03: unknown command {name!r}; known: {', '.join(sorted(commands)) or 'none'}",
              file=sys.stderr)
        return 2
    return int(commands[name].load()(rest) or 0)


def run() -> None:
    """The ``m03`` console script: :func:`main`, then exit — by the command's module's
    ``end_process(code)`` where it defines one, else ``sys.exit``. (``m03 cosim``'s ends the
    process without the C libraries' exit code, which an FMU's binary may bring:
    ``can_emulator.cosim.end_process``; other commands exit as usual, some waiting for threads
    of their own.)"""
    code = main()
    ep = _commands().get(sys.argv[1]) if len(sys.argv) > 1 else None
    end = getattr(sys.modules.get(ep.module), "end_process", None) if ep is not None else None
    if end is not None:
        end(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
