"""The plug-in's config groups (``controller/``). A package: Hydra counts a ``pkg://`` config
source as available only when it has an ``__init__.py`` (docs/plugins.md, step 2)."""
