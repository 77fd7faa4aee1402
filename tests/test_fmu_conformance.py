"""The FMUs are accepted by two independent checkers: fmpy's validation (schema and semantic
rules of FMI 2.0 / 3.0) and fmu-manipulation-toolbox's ``fmutool -check``; and their shipped
sources rebuild into a working binary with fmpy's own CMake-based build (a second build
system that reads only what the .fmu declares)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fmu_harness import pendulum_fmus  # noqa: F401  (fixture)

PROJECT_FMUS = [f"{m}_fmi{v}" for m in ("joint_bench", "m03") for v in (2, 3)]


def project_fmu(fmu_files, key) -> Path:
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    return fmu_files[key]


def check_fmu(path: Path):
    problems = validate_fmu(str(path))
    assert problems == [], f"fmpy validate: {problems}"
    tool = Path(sys.executable).with_name("fmutool")
    r = subprocess.run([str(tool), "-input", str(path), "-check"], capture_output=True, text=True)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    version = read_model_description(str(path)).fmiVersion[0]
    assert f"This FMU seems to be compliant with FMI-{version}.0" in text, text
    assert f"No semantic error against the FMI-{version} standard" in text, text


@pytest.mark.parametrize("version", [2, 3])
def test_test_plant_fmu_passes_fmpy_and_fmutool(pendulum_fmus, version):
    check_fmu(pendulum_fmus[version])


@pytest.mark.parametrize("key", PROJECT_FMUS)
def test_project_fmu_passes_fmpy_and_fmutool(fmu_files, key):
    check_fmu(project_fmu(fmu_files, key))


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_layout_and_description(pendulum_fmus, version):
    """Binaries for the FMI version's platform name, complete sources, units defined, the
    capability flags that the glue implements."""
    path = pendulum_fmus[version]
    names = set(zipfile.ZipFile(path).namelist())
    platform = "linux64" if version == 2 else "x86_64-linux"
    assert f"binaries/{platform}/mit_pendulum.so" in names
    doc = zipfile.ZipFile(path).read("documentation/index.html").decode()
    assert "joint.kd" in doc and "N.m.s/rad" in doc and "AK80-9 peak" in doc
    for f in ("model.h", "instance.c", "cosimulation.c", f"fmi{version}Functions.c", "config.h",
              "model_variables.c", "mit_pendulum_core.c", f"fmi{version}Functions.h"):
        assert f"sources/{f}" in names, f
    md = read_model_description(str(path))
    cs = md.coSimulation
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
    assert cs.canHandleVariableCommunicationStepSize
    if version == 3:
        assert "sources/buildDescription.xml" in names
    # FMI 2 <SourceFiles> / FMI 3 buildDescription.xml list exactly the shipped C files.
    listed = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert set(listed) == {n[len("sources/"):] for n in names
                           if n.startswith("sources/") and n.endswith(".c")}
    units = {u.name for u in md.unitDefinitions}
    by_name = {v.name: v for v in md.modelVariables}
    assert by_name["joint.kd"].unit == "N.m.s/rad" and "N.m.s/rad" in units
    nms = next(u for u in md.unitDefinitions if u.name == "N.m.s/rad").baseUnit
    assert (nms.kg, nms.m, nms.s, nms.rad) == (1, 2, -1, -1)
    assert by_name["mass"].variability == "fixed" and by_name["damping"].variability == "tunable"
    assert float(by_name["mass"].min) == 1e-6
    assert by_name["solver.substep"].causality == "parameter"
    # joint.tau feeds through from the MIT inputs; joint.q depends on the state only.
    outs = {u.variable.name: u for u in md.outputs}
    assert {d.name for d in outs["joint.tau"].dependencies} == {
        f"joint.{k}" for k in ("p_des", "v_des", "kp", "kd", "tau_ff", "enable")}
    assert outs["joint.q"].dependencies == []


@pytest.mark.parametrize("version", [2, 3])
def test_m03_description_metadata(fmu_files, version):
    """version, author, license and generation date on fmiModelDescription (the same attributes
    in FMI 2.0 and 3.0; the XML schema check is fmpy's validation above), ``mass.total`` a
    calculated parameter listed among the initial unknowns, and FMI 3's
    ``fixedInternalStepSize`` = the solver's sub-step (``solver.substep``'s start)."""
    import datetime as dt
    import xml.etree.ElementTree as ET
    from importlib import metadata
    path = project_fmu(fmu_files, f"m03_fmi{version}")
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    assert root.get("version") == metadata.version("m03-cosim")
    assert root.get("author") and root.get("copyright")
    assert root.get("license") == "BSD-3-Clause"
    when = dt.datetime.strptime(root.get("generationDateAndTime"), "%Y-%m-%dT%H:%M:%SZ")
    assert dt.datetime(2024, 1, 1) < when < dt.datetime.now() + dt.timedelta(days=1)
    md = read_model_description(str(path))
    by_name = {v.name: v for v in md.modelVariables}
    mass = by_name["mass.total"]
    assert (mass.causality, mass.variability, mass.initial) == ("calculatedParameter", "fixed",
                                                                "calculated")
    assert mass not in [u.variable for u in md.outputs]
    assert mass in [u.variable for u in md.initialUnknowns]
    if version == 3:
        cs = root.find("CoSimulation")
        assert float(cs.get("fixedInternalStepSize")) == float(by_name["solver.substep"].start)


def test_generation_date_is_deterministic(monkeypatch):
    """The generation date comes from SOURCE_DATE_EPOCH when set (reproducible builds), else the
    clone's HEAD commit: two builds of the same sources carry the same date."""
    from m03_plant.fmu_build import generation_date
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1781827200")
    assert generation_date() == "2026-06-19T00:00:00Z"
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    assert generation_date() == generation_date()


def test_reproducible_build(pendulum_fmus, tmp_path):
    """Same model, same tools: byte-identical .fmu (deterministic code, token and zip)."""
    from fmu_test_models import casadi_rk4_step, mit_pendulum
    from m03_plant.fmu_build import build_fmu
    model = mit_pendulum()
    again = build_fmu(model, 3, tmp_path, step_function=casadi_rk4_step(model), scheme="rk4")
    assert again.read_bytes() == pendulum_fmus[3].read_bytes()


@pytest.mark.skipif(shutil.which("cmake") is None and not
                    Path(sys.executable).with_name("cmake").exists(), reason="needs cmake")
@pytest.mark.parametrize("version", [2, 3])
def test_sources_rebuild_with_fmpy(pendulum_fmus, tmp_path, version):
    """fmpy rebuilds the binary from sources/ alone (its CMake project, its compiler flags);
    the rebuilt FMU simulates the same trajectory as ours."""
    from fmpy import extract
    from fmpy.build import build_platform_binary
    from fmu_harness import simulate
    platform = "linux64" if version == 2 else "x86_64-linux"
    unzipped = Path(extract(str(pendulum_fmus[version]), unzipdir=str(tmp_path / "unzipped")))
    shutil.rmtree(unzipped / "binaries")   # only the rebuilt binary can be simulated
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"]
    (tmp_path / "cmake").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "cmake")
    assert (unzipped / "binaries" / platform / "mit_pendulum.so").is_file()
    stripped = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(stripped, "w") as z:
        for f in sorted(unzipped.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(unzipped).as_posix())
    inputs = {"joint.kp": 20.0, "joint.kd": 0.5, "joint.p_des": 1.0}
    a = simulate(pendulum_fmus[version], inputs, 0.5, 1e-3, outputs=["joint.q"])
    b = simulate(stripped, inputs, 0.5, 1e-3, outputs=["joint.q"])
    assert abs(a["joint.q"] - b["joint.q"]).max() < 1e-12


@pytest.mark.parametrize("key", PROJECT_FMUS)
def test_sources_rebuilt_without_visibility_flags_export_only_fmi_and_model_symbols(
        fmu_files, key, tmp_path):
    """Built from the shipped sources with plain ``gcc -shared`` (no -fvisibility=hidden, as
    fmpy's CMake or another tool may build them), the binary exports only the FMI functions and
    symbols carrying the model identifier — nothing a host could mistake for its own (a host with
    its own ``doStep`` used to capture the FMU's calls). libm is a declared dependency: NEEDED in
    the binary linked as the build description says."""
    fmu = project_fmu(fmu_files, key)
    md = read_model_description(str(fmu))
    ident = md.coSimulation.modelIdentifier
    version = md.fmiVersion[0]
    src = tmp_path / "src"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(tmp_path / "fmu")
    shutil.copytree(tmp_path / "fmu" / "sources", src)
    c_files = sorted(p.name for p in src.glob("*.c"))
    if version == "3":
        desc = (tmp_path / "fmu" / "sources" / "buildDescription.xml").read_text()
        assert '<Library name="m"' in desc
    objs = []
    for c in c_files:
        o = tmp_path / (c + ".o")
        r = subprocess.run(["gcc", "-std=c99", "-O0", "-fPIC", "-c", str(src / c), "-o", str(o),
                            "-I", str(src)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        objs.append(str(o))
    so = tmp_path / f"{ident}.so"
    subprocess.run(["gcc", "-shared", "-o", str(so), *objs, "-lm"], check=True)
    exported = [line.split()[-1] for line in subprocess.run(
        ["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True).stdout.splitlines()]
    foreign = [n for n in exported if not (n.startswith(f"fmi{version}") or
                                           n.startswith(f"{ident}_"))]
    assert foreign == [], foreign
    assert f"{ident}_glue_doStep" in exported and "doStep" not in exported
    needed = subprocess.run(["readelf", "-d", str(so)], capture_output=True, text=True).stdout
    assert "libm.so" in needed
    # the shipped binary too
    shipped = next(tmp_path.glob(f"fmu/binaries/*/{ident}.so"))
    assert "libm.so" in subprocess.run(["readelf", "-d", str(shipped)], capture_output=True,
                                       text=True).stdout
