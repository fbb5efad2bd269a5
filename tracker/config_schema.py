"""Typed dataclass configs from YAML mappings, with errors that name the field and what it allows.

One builder for the model, tracker and training configs: each passes its own label (the first
words of every message) and exception class.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")


class _UniqueKeyLoader(yaml.SafeLoader):
    """A SafeLoader that refuses a key repeated in one mapping: PyYAML keeps the last copy, so a
    second ``mavlink:`` or ``security:`` section dropped every setting of the first (the speed
    clamp, signing) without a word."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`, PyYAML's to flatten
                continue
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            try:
                repeated = key in seen
            except TypeError:  # an unhashable key: the base class says so as a YAML error
                break
            if repeated:
                raise yaml.constructor.ConstructorError(
                    "while reading a mapping", node.start_mark, f"key {key!r} repeated", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


# Numbers as YAML 1.2 reads them, not PyYAML's YAML 1.1: `010` is 10 (it was 8, octal, so a
# system id 010 became 8), `1e3` a number (1.1 wants `1.0e+3`), and `1:30` (sexagesimal 90),
# `2024_05` (202405) and `0b11` stay strings, which a numeric option then refuses by name.
_INT, _FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
_UniqueKeyLoader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in (_INT, _FLOAT)]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_UniqueKeyLoader.add_implicit_resolver(
    _INT, re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$"), list("-+0123456789")
)
_UniqueKeyLoader.add_implicit_resolver(
    _FLOAT,
    re.compile(
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
    ),
    list("-+.0123456789"),
)


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    text = str(loader.construct_scalar(node))
    if text.startswith(("0o", "0x")):
        return int(text[2:], 8 if text[1] == "o" else 16)
    return int(text, 10)


_UniqueKeyLoader.add_constructor(_INT, _construct_int)


def load_yaml(source: Any) -> Any:
    """YAML text or stream parsed as ``yaml.safe_load`` does, but for numbers read as YAML 1.2
    reads them (above) and a repeated key being an error (a
    ``yaml.YAMLError`` naming the key and its line, as is an integer beyond Python's 4300-digit
    conversion limit, which PyYAML lets out as a ValueError)."""
    try:
        return yaml.load(source, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects
    except ValueError as exc:
        raise yaml.YAMLError(str(exc)) from None


def load_yaml_file(path: str | Path, error: type[Exception]) -> Any:
    """A UTF-8 YAML file parsed by :func:`load_yaml`; a parse error becomes ``error`` naming the
    file (a missing file stays FileNotFoundError)."""
    with open(path, encoding="utf-8") as fh:
        try:
            return load_yaml(fh)
        except yaml.YAMLError as exc:
            raise error(f"{path} is not valid YAML: {exc}") from None


def build_dataclass(cls: type[T], data: Any, label: str, error: type[Exception]) -> T:
    """``cls`` built from the mapping ``data``, every value checked against its field's type.

    Supported field types: nested dataclasses, ``Literal``, ``list[X]``, ``tuple[X, ...]``,
    ``X | None``, ``bool``, ``int``, ``float`` (finite; ints accepted), ``str`` and ``dict``
    (taken as given). Unknown keys and missing required fields are errors."""
    return _Builder(label, error).build(cls, data, "")  # type: ignore[no-any-return]


def apply_overrides(
    raw: dict[str, Any], overrides: list[str], error: type[Exception], top_level: bool = False
) -> dict[str, Any]:
    """Apply ``section.option=value`` strings (value parsed as YAML) to a copy of a raw mapping.

    Nested sections take a longer path (``control.supervisor.min_confidence=0.2``); with
    ``top_level`` a bare ``option=value`` sets a top-level key. A malformed override raises
    ``error`` naming it. The result still goes through :func:`build_dataclass`, so an unknown key
    or a wrong type is reported there."""
    if overrides and not isinstance(
        raw, dict
    ):  # a file of a list or a string (without overrides: the builder says so)
        raise error(f"expected a mapping of sections, got {type(raw).__name__}")
    out = copy.deepcopy(raw)
    form = "[section.]option=value" if top_level else "section.option=value"
    for item in overrides:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < (1 if top_level else 2) or not all(parts):
            raise error(f"override {item!r}: expected {form}")
        node = out
        for depth, name in enumerate(parts[:-1]):
            if node.get(name) is None:  # a section with every option commented out reads as null
                node[name] = {}
            node = node[name]
            if not isinstance(node, dict):
                raise error(f"override {item!r}: {'.'.join(parts[: depth + 1])} is not a section")
        try:
            node[parts[-1]] = load_yaml(text) if text.strip() else ""
        except yaml.YAMLError as exc:
            raise error(f"override {item!r}: the value is not valid YAML ({exc})") from None
    return out


class _Builder:
    def __init__(self, label: str, error: type[Exception]) -> None:
        self.label = label
        self.error = error

    def fail(self, where: str, text: str) -> Exception:
        return self.error(f"{self.label}: {where or 'top level'} {text}")

    def build(self, cls: type, data: Any, where: str) -> Any:
        if not isinstance(data, dict):
            raise self.fail(where, f"must be a mapping, got {data!r}")
        fields = dataclasses.fields(cls)
        names = sorted(f.name for f in fields)
        unknown = sorted(set(data) - set(names), key=str)
        if unknown:
            raise self.fail(where, f"has unknown field(s) {unknown}; allowed: {names}")
        missing = [
            f.name
            for f in fields
            if f.name not in data
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ]
        if missing:
            raise self.fail(where, f"lacks required field(s) {missing}")
        hints = get_type_hints(cls)
        return cls(**{k: self.convert(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()})

    def convert(self, hint: Any, value: Any, where: str) -> Any:
        origin, args = get_origin(hint), get_args(hint)
        if dataclasses.is_dataclass(hint):
            return self.build(hint, value, where)  # type: ignore[arg-type]
        if origin is Literal:
            if value not in args:
                raise self.fail(where, f"must be one of {list(args)}, got {value!r}")
            return value
        if args and type(None) in args:
            if value is None:
                return None
            (inner,) = (a for a in args if a is not type(None))
            return self.convert(inner, value, where)
        if origin in (list, tuple):
            if not isinstance(value, list | tuple):
                raise self.fail(where, f"must be a list, got {value!r}")
            items = [self.convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
            return items if origin is list else tuple(items)
        if hint is bool:
            if not isinstance(value, bool):
                raise self.fail(where, f"must be true or false, got {value!r}")
            return value
        if hint is int:
            if not isinstance(value, int) or isinstance(value, bool):
                raise self.fail(where, f"must be an integer, got {value!r}")
            return value
        if hint is float:
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise self.fail(where, f"must be a finite number, got {value!r}")
            try:
                number = float(value)
            except OverflowError:  # a 400-digit integer
                digits = len(str(value))
                raise self.fail(where, f"must be a finite number, got a {digits}-digit integer") from None
            if not math.isfinite(number):
                raise self.fail(where, f"must be a finite number, got {value!r}")
            return number
        if hint is str:
            if not isinstance(value, str):
                raise self.fail(where, f"must be a string, got {value!r}")
            return value
        if origin is dict or hint is dict:
            if not isinstance(value, dict):
                raise self.fail(where, f"must be a mapping, got {value!r}")
            return value
        raise TypeError(f"unsupported config field type {hint!r} at {where}")
