"""Every command and code block in the docs is run, so the docs cannot go stale.

Collected: the fenced blocks tagged ``sh``/``bash``/``shell`` (run with bash, ``set -euo
pipefail``) and ``python`` (run with this interpreter) in README.md and every Markdown page of
the packages. Untagged and ``text`` blocks are not code (diagrams, synopses, file formats).

A block runs in a scratch copy of the clone: a directory holding a symlink to each top-level
entry of the repository (so relative paths such as ``build/fmu/m03_fmi3.fmu`` resolve and
``results/`` is written into the scratch directory), with ``../shared`` beside it when the
repository has it, and the virtualenv's ``bin`` first on PATH (``m03``, ``python``) and a private bus socket folder (``M03_CAN_DIR``). Processes a
block starts in the background (``cmd &``) must still be running (or have exited 0) two seconds
after the block's last foreground command; they are then stopped.

A comment on the line before a block's fence changes how it is run:

    <!-- doc-test: skip REASON -->            not run here; the reason is required
    <!-- doc-test: slow -->                   run only by ``make test-all`` (pytest -m slow)
    <!-- doc-test: needs-vcan -->             run only where a kernel vcan0 exists
    <!-- doc-test: stand-in NAME=PATH -->     the scratch directory's NAME is the repo's PATH (a
                                              user's program the block names, e.g. ./my_driver)
    <!-- doc-test: serves -->                 the block serves until stopped (a server in the
                                              foreground): it passes when still running after
                                              SERVE_S seconds, or when it exited 0 before
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from conftest import need_shared, shared_dir

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md"] + [
    p for d in ("can_emulator", "m03_plant", "m03_ctrl", "fmu_src", "tests")
    for p in (ROOT / d).rglob("*.md") if not any(part.startswith(".") for part in p.parts)])
SHELL_TAGS = {"sh", "bash", "shell"}
RUN_TAGS = SHELL_TAGS | {"python"}
ANNOTATION = re.compile(r"<!--\s*doc-test:\s*(?P<kind>[a-z-]+)\s*(?P<arg>.*?)\s*-->")
FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>```+|~~~+)\s*(?P<tag>[\w+-]*)")
TIMEOUT_S = 240
SLOW_TIMEOUT_S = 1800     # a `slow` block runs experiments (make report: ~7 min at load 6)
SERVE_S = 8


@dataclass
class Block:
    page: Path
    line: int              # 1-based line of the opening fence
    tag: str
    code: str
    annotations: list[tuple[str, str]] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks_of(page: Path) -> list[Block]:
    """The fenced blocks of one page, with the doc-test comments right above each."""
    lines = page.read_text(encoding="utf-8").splitlines()
    found, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, fence = i, m["fence"]
        notes = []
        j = start - 1
        while j >= 0 and ANNOTATION.search(lines[j]):
            a = ANNOTATION.search(lines[j])
            notes.append((a["kind"], a["arg"]))
            j -= 1
        i += 1
        body = []
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        i += 1
        found.append(Block(page, start + 1, m["tag"].lower(), "\n".join(body) + "\n", notes))
    return found


ALL_BLOCKS = [b for p in PAGES for b in blocks_of(p)]
RUNNABLE = [b for b in ALL_BLOCKS if b.tag in RUN_TAGS]


def _param(block: Block):
    marks = []
    kinds = dict(block.annotations)
    if "slow" in kinds:
        marks.append(pytest.mark.slow)
    return pytest.param(block, id=block.id, marks=marks)


def _has_vcan() -> bool:
    return Path("/sys/class/net/vcan0").exists()


def _scratch_clone(tmp_path: Path, block: Block) -> Path:
    work = tmp_path / "clone"
    work.mkdir()
    for entry in ROOT.iterdir():
        if entry.name in {"results", ".git"}:
            continue
        (work / entry.name).symlink_to(entry)
    shared = shared_dir()
    if "../shared" in block.code:
        need_shared(shared, f"{block.id} uses ../shared: the shared folder")
    if shared.exists():
        (tmp_path / "shared").symlink_to(shared)
    for kind, arg in block.annotations:
        if kind == "stand-in":
            name, _, target = arg.partition("=")
            assert (ROOT / target).exists(), f"{block.id}: stand-in target {target} does not exist"
            (work / name.strip().lstrip("./")).symlink_to(ROOT / target.strip())
    return work


@pytest.mark.parametrize("block", [_param(b) for b in RUNNABLE])
def test_doc_block_runs(block: Block, tmp_path):
    kinds = dict(block.annotations)
    if "skip" in kinds:
        pytest.skip(f"doc-test skip: {kinds['skip']}")
    if "needs-vcan" in kinds and not _has_vcan():
        pytest.skip("needs a kernel vcan0 (none on this machine)")
    work = _scratch_clone(tmp_path, block)
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    env["M03_CAN_DIR"] = str(tmp_path / "can")   # a private bus socket folder per block
    if block.tag == "python":
        cmd = [sys.executable, "-c", block.code]
    else:
        script = ("set -euo pipefail\n" + block.code +
                  "\nsleep 2\n"
                  "for p in $(jobs -p); do\n"
                  "  if ! kill -0 \"$p\" 2>/dev/null; then wait \"$p\" || { echo \"background job $p"
                  " exited with $?\" >&2; exit 97; }; fi\n"
                  "done\n")
        cmd = ["bash", "-c", script]
    # output to files, not pipes: a block's background processes keep its pipes open
    out_path, err_path = tmp_path / "stdout", tmp_path / "stderr"
    with open(out_path, "w") as out_f, open(err_path, "w") as err_f:
        proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=out_f, stderr=err_f, text=True,
                                start_new_session=True)
        serves = "serves" in kinds
        limit = SERVE_S if serves else SLOW_TIMEOUT_S if "slow" in kinds else TIMEOUT_S
        try:
            proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            if not serves:
                proc.kill()
            else:
                os.killpg(proc.pid, 15)
                proc.returncode_if_serving = 0
            proc.wait()
        finally:
            try:
                os.killpg(proc.pid, 15)        # the block's background processes
            except ProcessLookupError:
                pass
    out, err = out_path.read_text()[-3000:], err_path.read_text()[-3000:]
    if getattr(proc, "returncode_if_serving", None) == 0:
        return                                 # still serving when stopped: it started fine
    assert proc.returncode == 0, (f"{block.id} exited {proc.returncode} (-9: did not finish in "
                                  f"{limit} s)\n--- stdout\n{out}\n--- stderr\n{err}")


def test_every_annotation_is_known_and_skips_say_why():
    for block in ALL_BLOCKS:
        for kind, arg in block.annotations:
            assert kind in {"skip", "slow", "needs-vcan", "stand-in", "serves"}, f"{block.id}: {kind}"
            if kind == "skip":
                assert arg, f"{block.id}: a doc-test skip needs its reason"
            if kind == "stand-in":
                assert "=" in arg, f"{block.id}: stand-in NAME=PATH"


def test_the_readme_opens_with_the_two_commands():
    first = blocks_of(ROOT / "README.md")[0]
    commands = [ln.split("#")[0].strip() for ln in first.code.splitlines() if ln.strip()]
    assert commands == ["make demo", "make test"], first.code


LINK = re.compile(r"\[[^\]]*\]\((?P<target>[^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path):
    text = page.read_text(encoding="utf-8")
    broken = [m["target"] for m in LINK.finditer(text)
              if "://" not in m["target"] and not m["target"].startswith("mailto:")
              and not (page.parent / m["target"]).exists()]
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


# -- option names in prose and blocks ------------------------------------------------------------
M03_OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")


def _m03_help_options(command: list[str]) -> set[str]:
    out = subprocess.run([sys.executable, "-m", "m03_plant.cli", *command, "--help"],
                         capture_output=True, text=True, cwd=ROOT).stdout
    return set(M03_OPTION.findall(out))


def test_every_m03_option_the_docs_name_exists():
    """Each ``--option`` written after ``m03 <command>`` on a line of the docs (code blocks,
    inline code, synopses; ``\\`` continuations joined) is an option of that command's
    ``--help``: a renamed or removed option cannot stay in a page no block runs. What follows
    ``--controller`` or `` -- `` is another program's command line."""
    from importlib.metadata import entry_points
    names = sorted((ep.name for ep in entry_points(group="m03.commands")), key=len, reverse=True)
    usage = re.compile(r"\bm03 (" + "|".join(map(re.escape, names)) + r")\b([^`|;&\n]*)")
    helps: dict[tuple[str, ...], set[str]] = {}
    wrong = []
    for page in PAGES:
        text = re.sub(r"\\\n\s*", " ", page.read_text(encoding="utf-8"))
        for line in text.splitlines():
            for m in usage.finditer(line):
                command, rest = [m[1]], m[2]
                sub = re.match(r"\s*(check|list)\b", rest) if m[1] == "wiring" else None
                if sub:
                    command.append(sub[1])
                rest = re.split(r" -- |--controller\b", rest)[0]
                for option in M03_OPTION.findall(rest):
                    key = tuple(command)
                    if key not in helps:
                        helps[key] = _m03_help_options(command)
                    if option not in helps[key]:
                        wrong.append(f"{page.relative_to(ROOT)}: m03 {' '.join(command)} "
                                     f"{option}: not in its --help ({line.strip()[:100]})")
    assert helps, "no m03 command line found in the docs"
    assert not wrong, "\n".join(wrong)


# -- documents the code names ----------------------------------------------------------------------
DOC_NAME = re.compile(r"(?<![\w./-])((?:[\w-]+/)*(?:[A-Z][\w-]*|docs/[\w-]+)\.md)\b")


def test_every_doc_the_packages_name_exists():
    """A Markdown page named in the packages' sources (``BUS.md``, ``can_emulator/COSIM.md``,
    ``docs/…`` of the shared folder; lower-case names such as ``report.md`` are files a run
    writes) exists beside the module, in its package, at the repository's root or in the
    shared folder."""
    shared = shared_dir()
    missing = []
    for package in ("can_emulator", "m03_plant", "m03_ctrl"):
        for src in sorted((ROOT / package).rglob("*.py")):
            for m in DOC_NAME.finditer(src.read_text(encoding="utf-8")):
                name = m[1]
                top = name.split("/")[0]
                if ("/" in name and not shared.exists() and not (ROOT / top).exists()
                        and not (ROOT / package / top).exists()):
                    continue          # (the shared folder's docs/, data/: not beside this clone)
                if not any((base / name).exists()
                           for base in (src.parent, ROOT / package, ROOT, shared)):
                    missing.append(f"{src.relative_to(ROOT)}: {name}")
    assert not missing, "documents named but not found:\n" + "\n".join(missing)
