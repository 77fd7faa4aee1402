"""Fuzzing the M03 FMU's shipped sources under AddressSanitizer + UndefinedBehaviorSanitizer.

``tests/fmu_fuzz_driver.c`` is compiled together with the FMU's ``sources/`` (glue, generated
core, FMI headers: exactly what the .fmu ships) with ``-fsanitize=address,undefined
-fno-sanitize-recover=all``, one binary per FMI version, and runs random FMI call sequences:
bad values (NaN, +-Inf, out of range, huge, subnormal, random bit patterns), unknown value
references, wrong call order, wrong communication points and step sizes, FMU state
get/set/free and serialize/deserialize with corrupted bytes, free and re-instantiate, NULL
instances and arrays. Any invalid memory access, leak or undefined behaviour aborts the run with
a sanitizer report; the driver also counts protocol violations (a status outside the standard's,
a valid instantiation refused, an intact serialized state refused). Sequence i is seeded with
SEED + i, so each can be replayed alone (``fmu_fuzz_driver TOKEN VARS SUBSTEP_VR SEED N i``).

The default run does 2 x 250 sequences; the ``slow`` one 2 x 5,000 (the figures in
README.md, "The FMUs"). The sanitized core object is cached beside the FMUs (it takes ~25 s of
CPU to compile)."""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

DRIVER = Path(__file__).with_name("fmu_fuzz_driver.c")
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer"]
SEED = 20261217
DEFAULT_SEQUENCES = 250     # per FMI version
SLOW_SEQUENCES = 5000       # per FMI version: 10,000 in all
ENV = {"ASAN_OPTIONS": "detect_leaks=1:exitcode=86:abort_on_error=0",
       "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
REPORT = re.compile(r"AddressSanitizer|LeakSanitizer|runtime error|UndefinedBehaviorSanitizer")

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed")


def _sanitizers_available(tmp: Path) -> bool:
    src = tmp / "probe.c"
    src.write_text("int main(void) { return 0; }\n")
    r = subprocess.run(["gcc", *SANITIZE, str(src), "-o", str(tmp / "probe")],
                       capture_output=True, text=True)
    return r.returncode == 0


def _vars_file(md, path: Path) -> None:
    """vr type start min max per line (the driver's value generator uses the ranges)."""
    def num(x, default):
        return default if x is None else repr(float(x))
    lines = []
    for v in md.modelVariables:
        if v.type == "Boolean":
            start = "1.0" if str(v.start).lower() == "true" else "0.0"
            lines.append(f"{v.valueReference} B {start} 0.0 1.0")
        else:
            lines.append(f"{v.valueReference} R {num(v.start, 'nan')} {num(v.min, '-inf')} "
                         f"{num(v.max, 'inf')}")
    path.write_text("\n".join(lines) + "\n")


def build_fuzzer(fmu: Path, work: Path, cache: Path) -> dict:
    """Compiles the driver with the FMU's shipped sources under the sanitizers; returns what
    running it needs."""
    md = read_model_description(str(fmu))
    version = int(md.fmiVersion[0])
    src = work / "sources"
    with zipfile.ZipFile(fmu) as z:
        for name in z.namelist():
            if name.startswith("sources/"):
                z.extract(name, work)
    ident = md.coSimulation.modelIdentifier
    core = src / f"{ident}_core.c"
    # the generated core is the same file in both FMI versions: compile it once
    key = hashlib.sha256(core.read_bytes() + (src / f"{ident}_core.h").read_bytes()
                         + repr(SANITIZE).encode()).hexdigest()[:24]
    obj = cache / f"{ident}_core-asan-{key}.o"
    if not obj.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = obj.with_name(f".{obj.name}.{os.getpid()}.partial")
        subprocess.run(["gcc", "-std=c99", "-O0", *SANITIZE, "-I", str(src), "-c", str(core),
                        "-o", str(tmp)], check=True, capture_output=True, text=True)
        tmp.replace(obj)
    glue = [f"fmi{version}Functions.c", "instance.c", "cosimulation.c", "model_variables.c"]
    exe = work / f"fuzz{version}"
    subprocess.run(["gcc", "-std=c99", "-O1", "-g", *SANITIZE, "-Wall", "-Wextra", "-Werror",
                    f"-DFUZZ_FMI={version}", "-I", str(src), str(DRIVER),
                    *(str(src / f) for f in glue), str(obj), "-o", str(exe), "-lm"],
                   check=True, capture_output=True, text=True)
    variables = work / "vars.txt"
    _vars_file(md, variables)
    token = md.guid if version == 2 else md.instantiationToken
    substep = next(v.valueReference for v in md.modelVariables if v.name == "solver.substep")
    return {"exe": exe, "token": token, "vars": variables, "substep_vr": substep,
            "version": version}


@pytest.fixture(scope="module")
def fuzzers(fmu_files, tmp_path_factory):
    from conftest import fmu_dir
    tmp = tmp_path_factory.mktemp("fuzz")
    if not _sanitizers_available(tmp):
        pytest.skip("gcc cannot build with -fsanitize=address,undefined here")
    out = {}
    for v in (2, 3):
        key = f"m03_fmi{v}"
        if key not in fmu_files:
            pytest.skip(f"{key}: model not in the registry yet")
        work = tmp / key
        work.mkdir()
        out[v] = build_fuzzer(fmu_files[key], work, fmu_dir() / ".fuzz-cache")
    return out


def run_fuzz(f: dict, seed: int, n: int, env_extra=None, check=True) -> dict:
    env = dict(os.environ, **ENV, **(env_extra or {}))
    r = subprocess.run([str(f["exe"]), f["token"], str(f["vars"]), str(f["substep_vr"]),
                        str(seed), str(n)], capture_output=True, text=True, env=env,
                       timeout=3600)
    if not check:
        return {"returncode": r.returncode, "stderr": r.stderr}
    assert not REPORT.search(r.stderr), f"sanitizer report (FMI {f['version']}):\n{r.stderr[-6000:]}"
    assert r.returncode == 0, f"exit {r.returncode}:\n{r.stdout}\n{r.stderr[-4000:]}"
    nums = dict(re.findall(r"(\w+) ([0-9a-f]+)", r.stdout))
    out = {k: (int(v) if k != "digest" else v) for k, v in nums.items()}
    out["stdout"] = r.stdout
    return out


def test_sanitizers_are_on(fuzzers):
    """The harness can fail: the canary (one byte read past a heap block) is reported (by
    UBSan's object-size check or ASan's heap-buffer-overflow, whichever sees it first) and the
    run stops."""
    for v in (2, 3):
        r = run_fuzz(fuzzers[v], SEED, 1, env_extra={"FUZZ_CANARY": "1"}, check=False)
        assert r["returncode"] != 0 and REPORT.search(r["stderr"]), r["stderr"][-2000:]
        assert "fmu_fuzz_driver.c" in r["stderr"]   # with the place


def _check(res: dict, n: int):
    assert res["sequences"] == n and res["violations"] == 0, res["stdout"]
    # the sequences got deep: initialised, stepped, restored serialized states
    assert res["initialised"] > n // 5 and res["steps_ok"] > n and res["states_restored"] > 0, \
        res["stdout"]
    assert res["states_refused"] > 0      # corrupted ones were met, and refused


@pytest.mark.parametrize("version", [2, 3])
def test_random_fmi_call_sequences_short(fuzzers, version):
    res = run_fuzz(fuzzers[version], SEED, DEFAULT_SEQUENCES)
    _check(res, DEFAULT_SEQUENCES)
    again = run_fuzz(fuzzers[version], SEED, 20)       # reproducible: same seeds, same calls
    assert again["digest"] == run_fuzz(fuzzers[version], SEED, 20)["digest"]


@pytest.mark.slow
def test_random_fmi_call_sequences_10k(fuzzers):
    """>= 10,000 sequences over both FMI versions, 0 crashes, 0 sanitizer reports (the figures
    in README.md)."""
    total = {"sequences": 0, "calls": 0}
    for version in (2, 3):
        res = run_fuzz(fuzzers[version], SEED, SLOW_SEQUENCES)
        _check(res, SLOW_SEQUENCES)
        print(f"FMI {version}: {res['stdout'].strip()}")
        for k in total:
            total[k] += res[k]
    assert total["sequences"] >= 10_000
    print(f"total: {total['sequences']} sequences, {total['calls']} calls, seeds {SEED}.."
          f"{SEED + SLOW_SEQUENCES - 1} per version, 0 violations, 0 sanitizer reports")
