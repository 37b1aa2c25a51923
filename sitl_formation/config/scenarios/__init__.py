"""Packaged scenarios: each ``NAME.toml`` here loads as ``load_scenario("NAME")``.

``paper.toml`` is the paper's Sec. V simulation and a commented example of every
field; :mod:`sitl_formation.config.scenario` documents the layout and the checks.

It imports nothing.
"""
