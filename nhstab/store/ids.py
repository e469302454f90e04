"""Run ids: a hash of the validated experiment plus the code that runs it (issue 4).

The experiment is the plain dict the runner builds (docs/architecture.md: top-level keys
:data:`EXPERIMENT_KEYS`). Its canonical JSON is what is hashed, so any sweeper, with or
without Hydra, gets the same id for the same experiment.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

__all__ = ["EXPERIMENT_KEYS", "OPTIONAL_KEYS", "canonical_json", "experiment_hash",
           "experiment_hashes", "run_id", "run_ids"]

#: the top-level keys of an experiment dict (docs/architecture.md); everything else is metadata
EXPERIMENT_KEYS = ("plant", "controller", "fidelity", "disturbance", "ic", "sim", "metrics")
#: top-level keys an experiment holds only when they are set (issue 13): the plant the
#: controller believes and the run's random uncertainty. A nominal experiment has neither, so
#: it hashes as it did before they existed.
OPTIONAL_KEYS = ("belief", "uncertainty")


def _path(parts: tuple) -> str:
    return "experiment" + "".join(f"[{p!r}]" for p in parts)


def _normalize(value: Any, parts: tuple) -> Any:
    # bool before int: bool is a subclass of int, and True must not hash like 1
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        v = float(value)
        # integral floats become ints so that 1 and 1.0 (and -0.0 and 0) hash alike, and large
        # integers (seeds) keep every digit instead of being squeezed through a double
        if math.isfinite(v) and v == math.floor(v):
            return int(v)
        return v
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{_path(parts)}: keys must be str, got {k!r} ({type(k).__name__})")
            out[k] = _normalize(v, parts + (k,))
        return out
    if isinstance(value, (list, tuple)):
        return [_normalize(v, parts + (i,)) for i, v in enumerate(value)]
    raise TypeError(
        f"{_path(parts)} = {value!r}: unsupported type {type(value).__module__}."
        f"{type(value).__qualname__} (an experiment is a plain dict of dict, list, str, int, "
        "float, bool and None; convert Hydra/OmegaConf or numpy objects first)"
    )


def canonical_json(experiment: dict) -> str:
    """The canonical JSON text of an experiment, the input of :func:`run_id`.

    Keys are sorted, separators carry no whitespace, integral floats are written as integers
    (so ``1`` and ``1.0`` give the same text) and tuples as lists. Non-finite floats are written
    as the tokens ``Infinity``, ``-Infinity`` and ``NaN``, which no string value can produce.

    Parameters
    ----------
    experiment
        A plain dict (str keys; values dict, list, tuple, str, int, float, bool or None).

    Returns
    -------
    str

    Raises
    ------
    TypeError
        If ``experiment`` is not a dict, or a key or value has another type; the message names
        the path of the offending entry, e.g. ``experiment['ic']['seed']``.
    """
    if not isinstance(experiment, dict):
        raise TypeError(
            f"experiment must be a plain dict, got {type(experiment).__module__}."
            f"{type(experiment).__qualname__}"
        )
    return json.dumps(_normalize(experiment, ()), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=False, allow_nan=True)


def experiment_hash(experiment: dict) -> str:
    """Hash of the experiment alone (16 hex digits), independent of the code version.

    ``sha256(canonical_json(experiment))``, first 16 hex digits. Two runs of one experiment under
    different versions of nhstab share this hash but not their :func:`run_id`, so a report can
    line up the same experiment across code versions.
    """
    return hashlib.sha256(canonical_json(experiment).encode()).hexdigest()[:16]


def run_id(experiment: dict) -> str:
    """The id of a run: 16 hex digits of a sha256 over the experiment and the code.

    ``sha256(canonical_json(experiment) + "\\0" + nhstab.__version__ + "\\0" +
    nhstab.source_hash() [+ "\\0" + plug-ins])``, first 16 hex digits (the plug-ins part,
    :func:`nhstab.registry.code_provenance`, only for a run on a plug-in law or plant).
    Key order and ``1`` vs ``1.0`` do not change it; any value, the package version, any byte
    of the ``nhstab/`` source or of a plug-in's package does.

    Parameters
    ----------
    experiment
        The validated experiment (docs/architecture.md), a plain dict; see
        :func:`canonical_json` for the accepted types.

    Raises
    ------
    TypeError
        As :func:`canonical_json`.
    """
    return _digest(canonical_json(experiment), experiment)


def _digest(text: str, experiment: dict, provenance: str | None = None) -> str:
    import nhstab  # at call time: the version and source hash are read where they are defined
    from nhstab.registry import code_provenance

    h = hashlib.sha256()
    h.update(text.encode())
    h.update(b"\0")
    h.update(str(nhstab.__version__).encode())
    h.update(b"\0")
    h.update(str(nhstab.source_hash()).encode())
    plugins = code_provenance(experiment) if provenance is None else provenance
    if plugins:  # a plug-in's name, version and source hash (empty for nhstab's own classes)
        h.update(b"\0")
        h.update(plugins.encode())
    return h.hexdigest()[:16]


def _dumps(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=True)


_encode_str = json.encoder.encode_basestring  # what json.dumps(ensure_ascii=False) writes


def _text(value: Any, parts: tuple, seen: dict) -> str:
    """``_dumps(_normalize(value, parts))`` written directly (the per-run part of a sweep: its
    swept section, e.g. ``ic`` with its seed, is a new dict per job): the same text, without
    the normalized copy and ``json.dumps``'s set-up per value. A list or dict held in
    ``seen`` (id -> (object, text)) is written once. Anything unusual (a non-str key, an
    unsupported type) goes to :func:`_normalize`, which raises its error."""
    if value is None:
        return "null"
    if value is True:
        return "true"
    if value is False:
        return "false"
    if isinstance(value, str):
        return _encode_str(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return int.__repr__(int(value))
    if isinstance(value, float):
        v = float(value)
        if math.isfinite(v):
            return int.__repr__(int(v)) if v == math.floor(v) else float.__repr__(v)
        return "NaN" if v != v else ("Infinity" if v > 0 else "-Infinity")
    if isinstance(value, dict | list | tuple):
        hit = seen.get(id(value))
        if hit is not None and hit[0] is value:
            return hit[1]
        if isinstance(value, dict):
            if not all(type(k) is str for k in value):
                return _dumps(_normalize(value, parts))  # raises, or a str subclass key
            text = "{" + ",".join(_encode_str(k) + ":" + _text(value[k], parts + (k,), seen)
                                  for k in sorted(value)) + "}"
        else:
            text = "[" + ",".join(_text(v, parts + (i,), seen)
                                  for i, v in enumerate(value)) + "]"
        if not isinstance(value, tuple):  # a tuple may be a new object each time
            seen[id(value)] = (value, text)
        return text
    return _dumps(_normalize(value, parts))  # raises its TypeError


def _texts(experiments, memo: dict):
    """``(experiment, canonical_json(experiment))`` of each, a section object seen before
    (in ``memo``, at any depth) written once."""
    # id(section) -> (section, its JSON), the section held alive; a key's JSON text and colon
    texts: dict[int, tuple[Any, str]] = memo.setdefault("texts", {})
    keys: dict[str, str] = memo.setdefault("keys", {})
    for exp in experiments:
        if not isinstance(exp, dict):
            canonical_json(exp)  # raises its TypeError
        parts = []
        for key in sorted(exp):  # what json.dumps(sort_keys=True) writes, one key at a time
            if not isinstance(key, str):
                canonical_json(exp)  # raises its TypeError
            value = exp[key]
            hit = texts.get(id(value))
            if hit is None or hit[0] is not value:
                hit = (value, _text(value, (key,), texts))
            name = keys.get(key)
            if name is None:
                name = keys[key] = _dumps(key) + ":"
            parts.append(name + hit[1])
        yield exp, "{" + ",".join(parts) + "}"


def run_ids(experiments, memo: dict | None = None) -> list[str]:
    """:func:`run_id` of each experiment, equal to it one by one; the canonical JSON of a
    top-level section object that several experiments share (the jobs of a sweep share all
    but the swept sections) is written once, and the plug-in provenance once per pair of
    ``_target_`` values.

    ``memo``: a dict kept across calls (e.g. one per sweep, or shared with
    :func:`experiment_hashes` of the same experiments) to share this work between them; it
    holds the sections it has seen.

    Raises
    ------
    TypeError
        As :func:`canonical_json`.
    """
    from nhstab.registry import code_provenance

    memo = {} if memo is None else memo
    provenance: dict[tuple, str] = memo.setdefault("provenance", {})  # per pair of targets
    out = []
    for exp, text in _texts(experiments, memo):
        targets = tuple(exp.get(k, {}).get("_target_") if isinstance(exp.get(k), dict)
                        else None for k in ("controller", "plant"))
        if targets not in provenance:
            provenance[targets] = code_provenance(exp)
        out.append(_digest(text, exp, provenance[targets]))
    return out


def experiment_hashes(experiments, memo: dict | None = None) -> list[str]:
    """:func:`experiment_hash` of each experiment, equal to it one by one, a shared section
    written once (``memo`` as :func:`run_ids`'s)."""
    memo = {} if memo is None else memo
    return [hashlib.sha256(text.encode()).hexdigest()[:16]
            for _, text in _texts(experiments, memo)]
