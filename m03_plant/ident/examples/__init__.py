"""Worked examples of user plants for ``m03 ident`` (model files built on the public API)."""
