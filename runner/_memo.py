"""What a batch builds once per section object: shared by the parsing and preparing of
:mod:`runner.experiment` and the record columns of :mod:`runner.columns`."""

from __future__ import annotations

from collections.abc import Hashable


class Memo(dict):
    """What was built from section objects, by their ids: a sweep's jobs share every section
    but the swept ones, so what is built from a section is built once per batch. The objects
    are held with what was built, so that their ids are not reused."""

    def once(self, kind: Hashable, objs: tuple, build):
        """``build()``, or what it returned for the same ``kind`` (what is built, with any
        value it depends on beside ``objs``) and the same objects ``objs``."""
        key = (kind, *map(id, objs))  # while kept, an object's id is its own: no other has it
        hit = self.get(key)
        if hit is None:
            hit = self[key] = (objs, build())
        return hit[1]
