"""The `m03` command line: a thin dispatcher over subcommands that each package registers.

Subcommands are found through the ``m03.commands`` entry-point group (see pyproject.toml), so the
plant, the emulator and the controller each own their commands and no package imports another's.
Each entry point names a function ``main(argv: list[str]) -> int``.
"""
from __future__ import annotations

import sys
from importlib.metadata import entry_points


def _commands() -> dict:
    return {ep.name: ep for ep in entry_points(group="m03.commands")}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: m03 <command> [options]\n\ncommands:")
        for name in sorted(commands):
            print(f"  {name}")
        print("\n`m03 <command> --help` for a command's options.")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"m03: unknown command {name!r}; known: {', '.join(sorted(commands)) or 'none'}",
              file=sys.stderr)
        return 2
    return int(commands[name].load()(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
