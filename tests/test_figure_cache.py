"""reports.figure_cache: a report part is reused only while what it is drawn from is unchanged."""

from __future__ import annotations

import pandas as pd

from reports import figure_cache
from reports.figure_cache import FigureCache


def _rows(value=1.0):
    return pd.DataFrame({"run_id": ["a", "b"], "settling_s": [value, float("inf")]})


def test_a_part_is_found_under_the_key_of_what_it_was_drawn_from(tmp_path):
    cache = FigureCache(tmp_path / "c")
    key = cache.key("case-section", "bs_ppr_1", _rows(), 4000)
    assert cache.get(key) is None
    cache.put(key, {"figures": [{"svg": "<svg/>", "caption": "c", "thesis": None}]})
    again = FigureCache(tmp_path / "c")
    assert again.get(again.key("case-section", "bs_ppr_1", _rows(), 4000))["figures"] == [
        {"svg": "<svg/>", "caption": "c", "thesis": None}]
    # any change of what is drawn, or of how, is another key
    others = {again.key("case-section", "bs_ppr_2", _rows(), 4000),
              again.key("case-section", "bs_ppr_1", _rows(1.0 + 1e-12), 4000),
              again.key("case-section", "bs_ppr_1", _rows(), 2000)}
    assert key not in others and len(others) == 3


def test_the_renderer_source_is_part_of_every_key(tmp_path, monkeypatch):
    cache = FigureCache(tmp_path)
    key = cache.key("x", _rows())
    monkeypatch.setattr(figure_cache, "renderer_hash", lambda: "another renderer")
    assert cache.key("x", _rows()) != key


def test_an_unreadable_or_foreign_entry_is_drawn_again(tmp_path):
    cache = FigureCache(tmp_path)
    k1, k2 = cache.key("one"), cache.key("two")
    (tmp_path / f"{k1}.json").write_text("{not json")
    (tmp_path / f"{k2}.json").write_text('{"key": "someone else", "figures": []}')
    assert cache.get(k1) is None and cache.get(k2) is None
    assert cache.misses == 2 and cache.hits == 0


def test_prune_keeps_only_the_parts_this_build_used(tmp_path):
    old = FigureCache(tmp_path)
    for name in ("kept", "stale"):
        old.put(old.key(name), {"figures": []})
    new = FigureCache(tmp_path)
    assert new.get(new.key("kept")) is not None
    new.put(new.key("drawn"), {"figures": []})
    new.prune()
    assert sorted(p.stem for p in tmp_path.iterdir()) == sorted(
        [new.key("kept"), new.key("drawn")])


def test_without_a_directory_nothing_is_kept(tmp_path):
    cache = FigureCache(None)
    cache.put(cache.key("x"), {"figures": []})
    assert cache.get(cache.key("x")) is None
    cache.prune()
