"""Recipes: recorded, seeded commands that build the project's shipped bundles from data to bundle.

Each recipe is a module run with ``python -m export.recipes.<name> --out models/<name>.edgebundle``.
"""
