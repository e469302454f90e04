"""Hydra config groups of ``nhstab-run`` (docs/configs.md), shipped as package data.

The YAML files live inside the ``runner`` package so that ``@hydra.main`` finds them from an
editable install and from a regular ``pip install .`` alike; this module only makes the folder
an importable package (Hydra reads it as ``pkg://runner.conf``).
"""
