"""Model registry: ``build(name, params=None | path | dict, effects=()) -> PlantModel``.

Models: ``m03`` (the sagittal biped), ``joint_bench`` (one AK80-9 + one 3:1 cable joint),
``simple_pendulum`` and ``double_pendulum`` (the DFKI real-data rigs). Each model module has
``assemble(pf, effects) -> (PlantBuilder, build kwargs)`` and is a few lines on the shared blocks.
"""
from __future__ import annotations

import importlib
from typing import Mapping

from ..framework import PlantModel
from ..params import ParamFile, resolve_params

MODELS = ("m03", "joint_bench", "simple_pendulum", "double_pendulum")


def _module(name: str):
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; known models: {', '.join(MODELS)}")
    return importlib.import_module(f"{__name__}.{name}")


def assemble(name: str, params=None, effects=()):
    """The model's PlantBuilder before ``build`` (tree, drives, contacts) and the build kwargs;
    used by the MJCF generator to read the same structure."""
    module = _module(name)
    pf = params if isinstance(params, ParamFile) else resolve_params(name, params)
    from ..effects import EffectSpec

    # effects the parameter file switches on ([[effects]], e.g. written by m03 ident), then the caller's
    declared = tuple(EffectSpec(n, w, p) for n, w, p in pf.effects)
    return module.assemble(pf, declared + tuple(effects))


def build(name: str, params: None | str | Mapping[str, float] = None, effects=()) -> PlantModel:
    """Build a plant. ``params``: None (packaged defaults), a TOML path, or a dict of overrides
    of the defaults. ``effects``: EffectSpec list (m03_plant.effects). Raises KeyError for an
    unknown model or effect, ParameterError for a bad parameter."""
    builder, kwargs = assemble(name, params, effects)
    return builder.build(**kwargs)
