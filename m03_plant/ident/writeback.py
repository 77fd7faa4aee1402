"""``--write-params``: the final model of the loop as a plant parameter file.

The file is the plant's parameter file (the one ``--params`` gave, else the packaged default)
with the fitted values of the declared model's parameters replaced, and one ``[[effects]]`` table
per added effect with its identified parameters (format: ``m03_plant.params``). Building the plant
from it (``m03_plant.models.build(name, path)``) gives the identified model — the same equations
the FMU is generated from.
"""
from __future__ import annotations

import time
import tomllib
from pathlib import Path

import tomli_w

from .errors import PlantError


def write_params_file(source, final, path) -> str:
    """Write ``final`` (a loop Stage) for the plant ``source`` (a PlantSource) to ``path``."""
    from ..params import default_path

    if source.name not in ("m03", "joint_bench", "simple_pendulum", "double_pendulum"):
        raise PlantError("--write-params needs a framework plant (its parameter file format); "
                         f"{source.plant!r} is a model file")
    src = Path(source.params) if source.params else default_path(source.name)
    doc = tomllib.loads(src.read_text())
    values = final.params()
    for name, entry in doc.get("parameters", {}).items():
        if name in values and float(entry["value"]) != values[name]:
            entry["value"] = values[name]
            note = "fitted by m03 ident"
            if "why" in entry:
                entry["why"] = f"{entry['why']} [{note}]"
            elif "source" in entry:
                entry["source"] = f"{entry['source']} [{note}]"
    effects = list(doc.get("effects", []))
    for e in effects:   # effects the file declared were refitted too
        prefix = f"{e['where']}.{e['name']}." if isinstance(e["where"], str) else None
        if prefix:
            for k, v in values.items():
                if k.startswith(prefix):
                    e.setdefault("params", {})[k[len(prefix):]] = v
    declared = {(e["name"], e["where"] if isinstance(e["where"], str) else tuple(e["where"])) for e in effects}
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for eff, where in final.effects:
        if (eff, where) in declared:
            continue
        prefix = f"{where}.{eff}."
        effects.append({"name": eff, "where": where,
                        "params": {k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix)},
                        "why": f"identified by m03 ident ({stamp})"})
    if effects:
        doc["effects"] = effects
    path = Path(path)
    path.write_text(tomli_w.dumps(doc))
    return str(path)
