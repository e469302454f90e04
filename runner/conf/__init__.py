"""Hydra config groups of ``nhstab-run`` (docs/configs.md), shipped as package data inside
the ``runner`` package, so that an editable and a regular ``pip install .`` find them alike;
this module makes the folder an importable package (Hydra reads it as ``pkg://runner.conf``)."""
