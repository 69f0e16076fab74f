"""Recipes: the recorded, deterministic commands that rebuild the shipped bundles in ``models/``.

A recipe makes its data, trains a model from :mod:`export.models` and exports it through
:func:`export.export_bundle` (the one pipeline); it records its own command line, configuration and
held-out metrics in the bundle's manifest (``provenance`` and ``training``).

- :mod:`export.recipes.camera_angle` — the camera leaning-angle CNN (seed 004), 64 and 96 px::

      python -m export.recipes.camera_angle --size 64 --out models/camera_angle_64.edgebundle
"""
