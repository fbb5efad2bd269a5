"""The one typed-config builder behind the model, tracker and training configs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import pytest

from tracker.config_schema import build_dataclass


class SchemaError(ValueError):
    pass


@dataclass(frozen=True)
class Inner:
    size: int = 8
    kind: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Outer:
    name: str
    rate: float = 1.0
    limit: int | None = None
    factors: tuple[float, ...] = (1.0,)
    inners: list[Inner] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    flag: bool = False
    inner: Inner = field(default_factory=Inner)


def _build(data: Any) -> Outer:
    return build_dataclass(Outer, data, "demo config", SchemaError)


def test_values_are_converted_to_their_field_types():
    cfg = _build({"name": "x", "rate": 2, "factors": [1, 2.5], "inners": [{"size": 3}], "extra": {"k": 1}})
    assert cfg.rate == 2.0 and isinstance(cfg.rate, float)
    assert cfg.factors == (1.0, 2.5) and cfg.inners == [Inner(size=3)] and cfg.extra == {"k": 1}
    assert cfg.limit is None and _build({"name": "x", "limit": 4}).limit == 4
    # as the daemon's and control's readers do: an integer is refused only past a float's range
    assert _build({"name": "x", "rate": 10**305}).rate == 1e305


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({}, r"top level lacks required field\(s\) \['name'\]"),
        ({"name": "x", "nmae": 1}, r"unknown field\(s\) \['nmae'\]; allowed: \['extra'"),
        ({"name": "x", "rate": float("nan")}, "rate must be a finite number"),
        ({"name": "x", "rate": True}, "rate must be a finite number"),
        ({"name": "x", "rate": 10**400}, "rate must be a finite number, got a 401-digit integer"),
        ({"name": "x", "limit": 2.5}, "limit must be an integer"),
        ({"name": "x", "flag": "yes"}, "flag must be true or false"),
        ({"name": "x", "factors": 3}, "factors must be a list"),
        ({"name": "x", "inners": [{"kind": "c"}]}, r"inners\[0\]\.kind must be one of \['a', 'b'\]"),
        ({"name": "x", "inner": [1]}, "inner must be a mapping"),
        ({"name": "x", "extra": [1]}, "extra must be a mapping"),
        ({"name": 3}, "name must be a string"),
        ([1], "top level must be a mapping"),
    ],
)
def test_bad_values_are_named_in_the_error(data, message):
    with pytest.raises(SchemaError, match=message) as err:
        _build(data)
    assert str(err.value).startswith("demo config: ")


def test_load_yaml_refuses_repeated_keys_as_yaml_errors_and_keeps_merge_keys():
    import yaml

    from tracker.config_schema import load_yaml

    # a merge key is no repetition: the anchored mapping's keys, then the mapping's own
    assert load_yaml("b: &b {a: 1}\nx: {<<: *b, a: 2}\n")["x"] == {"a": 2}
    for text in ("a: 1\na: 2\n", "? [1, 2]\n: 1\n", "a: " + "9" * 5000 + "\n"):
        with pytest.raises(yaml.YAMLError):  # not a TypeError or ValueError: a traceback, exit 1
            load_yaml(text)
