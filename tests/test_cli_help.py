"""`m03 --help` lists every registered command with its one-line description."""
from importlib.metadata import entry_points

import pytest

from m03_plant.cli import describe, main

COMMANDS = sorted(entry_points(group="m03.commands"), key=lambda ep: ep.name)


def test_help_lists_every_command_with_a_description(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out.splitlines()
    listed = {line.split()[0]: line.split(None, 1)[1:] for line in out if line.startswith("  ")}
    assert set(listed) == {ep.name for ep in COMMANDS}
    missing = [name for name, desc in listed.items() if not desc]
    assert not missing, f"commands without a one-line description: {missing}"


@pytest.mark.parametrize("ep", COMMANDS, ids=lambda ep: ep.name)
def test_each_description_is_one_short_line(ep):
    text = describe(ep)
    assert text and "\n" not in text and len(text) <= 110, (ep.name, text)
    assert not text.startswith("``"), f"{ep.name}: the ``m03 {ep.name}``: prefix was not stripped"


@pytest.mark.parametrize("ep", COMMANDS, ids=lambda ep: ep.name)
def test_each_command_answers_help(ep, capsys):
    try:
        code = main([ep.name, "--help"])
    except SystemExit as exc:          # argparse's --help exits
        code = exc.code
    out = capsys.readouterr().out
    assert code in (0, None), (ep.name, code)
    assert "usage" in out.lower(), (ep.name, out[:500])


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2
    assert main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err
