"""The residual loop: measured data in, the effect the model lacks and the error before/after out.

``run(plant, data, columns, params=None, out=None, write_params=None) -> report dict`` — see
:mod:`m03_plant.ident.run`; the command line is ``m03 ident`` (:mod:`m03_plant.ident.cli`).
Modules: ``data`` (logs and column maps), ``units``, ``preprocess`` (despiking, resampling,
Savitzky–Golay), ``fit`` (equation error on any PlantModel), ``loop`` (held-out scoring of the
effect library), ``diagnostics``, ``report``, ``plants`` (framework plant or a user's model file),
``synth`` (logs from a truth plant with undeclared effects), ``writeback`` (--write-params).
"""
from __future__ import annotations

from .errors import DataError, IdentError, MapError, PlantError
from .run import run

__all__ = ["run", "IdentError", "MapError", "DataError", "PlantError"]
