"""Overriding a scenario's values without copying its TOML: ``--set KEY=VALUE`` and overlay
files, merged into the parsed document before the loader validates it.

- ``--set cost.Q='[[1, 0], [0, 0.001]]'``: the dotted KEY addresses the scenario's tables
  (``cost.Q``, ``bounds.W``, ``filter.criterion``, ``axes.X.a``, ``arm.force_bound_N``,
  ``steps``); VALUE is a TOML value (a number, a matrix as nested arrays, ``true``, a
  quoted string). A bare word such as ``trace`` is taken as the string "trace".
- ``--overlay FILE.toml``: a small TOML document merged over the scenario: tables merge
  key by key, any other value (a number, a matrix, a bound written as ``{ form = ... }``)
  replaces the scenario's.

Overlays apply first (in order), then the ``--set`` values (in order). The merged document
is validated by the loader like any scenario; its error then also names the override
behind it, e.g. ``[cost].Q: expected (2, 2), found (3, 3) (from --set cost.Q)`` on the
command line, ``(from overrides['cost.Q'])`` from Python.

A ``--set`` VALUE is one TOML value: text after it (another ``key = value`` line) is
refused, as is nesting deeper than the parser takes.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robq_sim.errors import ConfigError
from robq_sim.scenarios.toml_text import read_toml_text

if TYPE_CHECKING:
    from robq_sim.scenarios import Scenario

__all__ = ["Override", "apply_overrides", "merge", "parse_set", "parse_value"]

_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")
_KEY_PART = re.compile(r"[A-Za-z0-9_\-]+")
#: The loader's "unknown key(s) ['a', 'b']" (the list only, not the expected keys after it).
_UNKNOWN = re.compile(r"unknown key\(s\) (\[[^\]]*\])")

#: One override: the dotted key as written, its path, its value.
Override = tuple[str, tuple[str, ...], Any]


def parse_value(key: str, text: str, label: str | None = None) -> Any:
    """``text`` as one TOML value (a bare word is a string); ConfigError naming the
    override by ``label`` (default ``--set KEY``)."""
    label = f"--set {key}" if label is None else label
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError as exc:
        if _BARE_WORD.fullmatch(text.strip()):
            return text.strip()
        raise ConfigError(
            f"{label}: expected a TOML value (a number, [[1, 0], [0, 1]], true, \"text\"), "
            f"found {text!r} ({exc})"
        ) from exc
    except RecursionError:
        raise ConfigError(f"{label}: expected arrays nested at most as deep as a matrix, "
                          f"found nesting too deep to parse") from None
    extra = sorted(set(doc) - {"v"})
    if extra:
        raise ConfigError(f"{label}: expected one TOML value, found more text after it "
                          f"(defining {extra}): {text!r}")
    return doc["v"]


def _path(key: str, what: str) -> tuple[str, ...]:
    parts = tuple(key.split("."))
    if not key or not all(_KEY_PART.fullmatch(p) for p in parts):
        raise ConfigError(f"{what}: expected a dotted key such as cost.Q, found {key!r}")
    return parts


def parse_set(text: str, label: str = "--set", origin: str = "cli") -> Override:
    """``"cost.Q=[[1, 0], [0, 0.001]]"`` -> ("cost.Q", ("cost", "Q"), [[1, 0], [0, 0.001]]);
    errors name a malformed override by ``label`` (``--set``, or ``overrides[i]`` from
    Python) and a bad value by its key (``--set cost.Q``, or ``overrides['cost.Q']``)."""
    if not isinstance(text, str):
        raise ConfigError(f"{label}: expected 'KEY=VALUE' text, found {type(text).__name__}")
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep:
        raise ConfigError(f"{label}: expected KEY=VALUE such as cost.Q='[[1, 0], [0, 0.001]]', "
                          f"found {text!r}")
    return key, _path(key, label), parse_value(key, value.strip(), _label(key, origin))


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` merged into a copy of ``base``: tables (dicts) key by key, other values
    replace; a bound schedule (a table with ``form``) replaces as one value."""
    out = dict(base)
    for k, v in over.items():
        old = out.get(k)
        if isinstance(v, Mapping) and isinstance(old, Mapping) and "form" not in v:
            out[k] = merge(old, v)
        else:
            out[k] = v
    return out


def _set(doc: Mapping[str, Any], key: str, path: tuple[str, ...], value: Any,
         origin: str = "cli") -> dict[str, Any]:
    """A copy of ``doc`` with the value at ``path`` replaced by ``value`` (missing tables
    are created; a key cannot pass through a value)."""
    out = dict(doc)
    node = out
    for i, part in enumerate(path[:-1]):
        child = node.get(part)
        if child is None:
            child = {}
        elif not isinstance(child, Mapping):
            raise ConfigError(f"{_label(key, origin)}: {'.'.join(path[:i + 1])} is a value ({child!r}), "
                              "not a table")
        child = dict(child)
        node[part] = child
        node = child
    node[path[-1]] = value
    return out


def _loader_names(path: tuple[str, ...]) -> set[str]:
    """How the loader names the key at ``path`` in its errors: ("steps",) -> "steps",
    ("cost",) -> "[cost]", ("cost", "Q") -> "[cost].Q", ("systems", "a", "A") -> "[systems.a].A"."""
    if not path:
        return {"scenario"}
    if len(path) == 1:
        return {f"[{path[0]}]", path[0]}
    if path[0] == "systems":
        return {f"[systems.{path[1]}]" + "".join(f".{p}" for p in path[2:])}
    return {f"[{path[0]}]" + "".join(f".{p}" for p in path[1:])}


def _names_key(message: str, path: tuple[str, ...]) -> bool:
    """Whether a loader error names the key at ``path``: the key itself, a key inside it,
    or the key as unknown in its table."""
    head = message.split(":", 1)[0]
    names = _loader_names(path)
    inside = any(head.startswith(n + sep) for n in names for sep in ".[")
    listed = _UNKNOWN.search(message)
    unknown = head in _loader_names(path[:-1]) and listed is not None and f"'{path[-1]}'" in listed[1]
    return head in names or inside or unknown


def _leaf_paths(doc: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for k, v in doc.items():
        if isinstance(v, Mapping) and "form" not in v:
            out += _leaf_paths(v, (*prefix, str(k))) or [(*prefix, str(k))]
        else:
            out.append((*prefix, str(k)))
    return out


def _label(key: str, origin: str) -> str:
    """How an error names the override of ``key``: ``--set cost.Q`` or ``overrides['cost.Q']``."""
    return f"--set {key}" if origin == "cli" else f"overrides[{key!r}]"


def _blame(message: str, overrides: Sequence[Override],
           overlays: Sequence[tuple[str, Mapping[str, Any]]], origin: str = "cli") -> str:
    """``message`` with the overrides it concerns (a --set key, or an overlay's key); all
    of them when it names none."""
    ov = "--overlay"
    hits = [_label(key, origin) for key, path, _ in overrides if _names_key(message, path)]
    for name, doc in overlays:
        keys = [".".join(p) for p in _leaf_paths(doc) if _names_key(message, p)]
        if keys:
            hits.append(f"{ov} {name} ({', '.join(keys)})")
    if not hits:
        hits = [f"{ov} {o}" for o, _ in overlays] + [_label(k, origin) for k, _, _ in overrides]
    return f"{message} (from {', '.join(hits)})"


def _read_overlay(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--overlay: expected a TOML file, found {str(p)!r} (no such file)")
    try:
        return tomllib.loads(read_toml_text(p, "--overlay"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--overlay {p}: not valid TOML: {exc}") from exc


def _as_overrides(sets: Mapping[str, Any] | Iterable[str], origin: str = "cli") -> list[Override]:
    if isinstance(sets, Mapping):
        return [(str(k), _path(str(k), "overrides" if origin == "python" else "--set"), v)
                for k, v in sets.items()]
    if isinstance(sets, str):
        sets = [sets]
    if origin == "cli":
        return [parse_set(s) for s in sets]
    return [parse_set(s, f"overrides[{i}]", origin) for i, s in enumerate(sets)]


def apply_overrides(
    doc: Mapping[str, Any],
    source: str,
    sets: Mapping[str, Any] | Iterable[str] = (),
    overlays: Iterable[str | Path] = (),
    *,
    parse: Callable[[Mapping[str, Any], str], Scenario],
    origin: str = "cli",
) -> Scenario:
    """Merge ``overlays`` (TOML files, in order) then ``sets`` (``"KEY=VALUE"`` strings,
    or a mapping of dotted key -> value) into the parsed scenario ``doc``, and validate
    the result with ``parse(doc, source)`` (the loader's ``parse_scenario``, passed in so
    that this module does not import the package that imports it). The Scenario's
    ``overrides`` records them ({"overlay": [...], "set": {...}}).
    ConfigError: a malformed override, or the loader's error naming the override too
    (``origin``: ``"cli"`` names it ``--set KEY``, ``"python"`` ``overrides['KEY']``)."""
    if origin not in ("cli", "python"):
        raise ConfigError(f"origin: expected 'cli' or 'python', found {origin!r}")
    ovs = _as_overrides(sets, origin)
    files = [str(o) for o in overlays]
    docs = [(f, _read_overlay(f)) for f in files]
    merged: dict[str, Any] = dict(doc)
    for _, over in docs:
        merged = merge(merged, over)
    for key, path, value in ovs:
        merged = _set(merged, key, path, value, origin)
    try:
        sc = parse(merged, source)
    except ConfigError as exc:
        raise ConfigError(_blame(str(exc), ovs, docs, origin)) from exc
    record = {"overlay": files, "set": {k: _jsonable(v) for k, _, v in ovs}}
    return sc.with_overrides(overrides=record)


def _jsonable(value: Any) -> Any:
    """TOML values as JSON takes them (dates as text)."""
    return json.loads(json.dumps(value, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))
