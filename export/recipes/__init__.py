"""Recipes: recorded, seeded commands that build the project's shipped bundles from data to bundle.

Each recipe is a module run with ``python -m export.recipes.<name> --out models/<name>.edgebundle``.
A recipe makes its data, trains a model from :mod:`export.models` and exports it through
:func:`export.export_bundle` (the one pipeline); it records its own command line, configuration and
held-out metrics in the bundle's manifest (``provenance`` and ``training``).
What the recipes share lives in two modules: :mod:`export.recipes.shared` (the config's JSON form,
regression training, calibration and parity picks, provenance, the weights-and-export step) and
:mod:`export.recipes.cli` (the single-bundle command line).

- :mod:`export.recipes.roll_sideslip` — the van roll + sideslip MLP (seed 000).
- :mod:`export.recipes.camera_angle` — the camera leaning-angle CNN (seed 004), 64 and 96 px::

      python -m export.recipes.camera_angle --size 64 --out models/camera_angle_64.edgebundle --train-frames 30000 --epochs 8
      python -m export.recipes.camera_angle --evaluate-photos models/camera_angle_64.edgebundle   # on real photos
"""
