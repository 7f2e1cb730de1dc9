"""Config serialisation: frozen config dataclasses <-> JSON that round-trips to equal objects.

`encode(config)` turns a (nested) frozen dataclass into plain JSON values:

- a dataclass becomes an object with its init fields and `"__class__": "module.QualName"`;
- a tuple becomes a list (decoded back to a tuple: frozen configs hold tuples, never lists);
- a float inf/NaN becomes `{"__float__": "inf" | "-inf" | "nan"}` (JSON has none);
- None, bool, int, float, str stay; numpy scalars become the Python scalars of equal value;
  a dict with string keys stays a dict.

`decode(value)` rebuilds the objects by calling each class's constructor, so its validation
(`__post_init__`) runs again. Only dataclasses defined in wpjax's own packages (`wpjax`,
`envs`) are encoded or decoded: a JSON file can name no other class, and nothing is pickled.

`dumps(config)` is the canonical form (sorted keys, no spaces): equal configs give equal strings,
which is what `wpjax.fingerprint` hashes.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from typing import Any

import numpy as np

from wpjax.errors import ConfigError

__all__ = ["ALLOWED_PACKAGES", "encode", "decode", "dumps", "loads", "class_path"]

ALLOWED_PACKAGES = ("wpjax", "envs")
"""Top-level packages whose dataclasses may appear in a config JSON."""

_CLASS = "__class__"
_FLOAT = "__float__"


def _allowed_module(module: str) -> bool:
    return module.split(".", 1)[0] in ALLOWED_PACKAGES


def class_path(cls: type) -> str:
    """'module.QualName' of a config class (what `encode` writes under "__class__")."""
    return f"{cls.__module__}.{cls.__qualname__}"


def encode(obj: Any, *, where: str = "config") -> Any:
    """JSON-able form of a config: nested dataclasses, tuples, None and scalars (see module doc).

    Raises ConfigError naming the field (`where`, e.g. "config.trunk.betas") for values that
    would not round-trip: lists, sets, arrays, callables, dataclasses from outside wpjax.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        if not _allowed_module(cls.__module__):
            raise ConfigError(
                f"{where}: {class_path(cls)} is not a wpjax config class; only dataclasses of "
                f"the packages {ALLOWED_PACKAGES} can be saved"
            )
        out: dict[str, Any] = {_CLASS: class_path(cls)}
        for f in dataclasses.fields(obj):
            if f.init:
                out[f.name] = encode(getattr(obj, f.name), where=f"{where}.{f.name}")
        return out
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int | np.integer) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if math.isnan(x):
            return {_FLOAT: "nan"}
        if math.isinf(x):
            return {_FLOAT: "inf" if x > 0 else "-inf"}
        return x
    if isinstance(obj, tuple):
        return [encode(v, where=f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        bad = [k for k in obj if not isinstance(k, str)]
        if bad or _CLASS in obj or _FLOAT in obj:
            raise ConfigError(f"{where}: a dict in a config needs plain string keys, got {bad}")
        return {k: encode(v, where=f"{where}.{k}") for k, v in obj.items()}
    raise ConfigError(
        f"{where}: a {type(obj).__name__} cannot be saved in a config (use None, bool, int, "
        "float, str, tuples, string-keyed dicts or wpjax config dataclasses)"
    )


def _resolve(path: str, where: str) -> type:
    module, _, name = path.rpartition(".")
    if not module or not _allowed_module(module):
        raise ConfigError(f"{where}: class {path!r} is not in the packages {ALLOWED_PACKAGES}")
    try:
        obj: Any = importlib.import_module(module)
    except ImportError:
        # a nested class: 'pkg.mod.Outer.Inner'
        module, _, outer = module.rpartition(".")
        try:
            obj = getattr(importlib.import_module(module), outer)
        except (ImportError, AttributeError):
            raise ConfigError(f"{where}: cannot import the module of class {path!r}") from None
    for part in name.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"{where}: no class {path!r} in this wpjax (renamed or removed?)")
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise ConfigError(f"{where}: {path!r} is not a config dataclass")
    return obj


def decode(value: Any, *, where: str = "config") -> Any:
    """Objects from `encode`'s JSON form: dataclasses rebuilt (validated), lists as tuples."""
    if isinstance(value, list):
        return tuple(decode(v, where=f"{where}[{i}]") for i, v in enumerate(value))
    if isinstance(value, dict):
        if _FLOAT in value:
            if len(value) != 1 or value[_FLOAT] not in ("nan", "inf", "-inf"):
                raise ConfigError(f"{where}: bad special float {value}")
            return float(value[_FLOAT])
        if _CLASS in value:
            cls = _resolve(str(value[_CLASS]), where)
            fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
            kwargs = {}
            for k, v in value.items():
                if k == _CLASS:
                    continue
                if k not in fields:
                    raise ConfigError(
                        f"{where}: {cls.__name__} has no field {k!r} (written by another wpjax?)"
                    )
                kwargs[k] = decode(v, where=f"{where}.{k}")
            try:
                return cls(**kwargs)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{where}: {cls.__name__}(...) rejected the saved values: "
                                  f"{e}") from None
        return {k: decode(v, where=f"{where}.{k}") for k, v in value.items()}
    return value


def dumps(obj: Any, *, indent: int | None = None) -> str:
    """Canonical JSON of a config (sorted keys; no spaces unless `indent`)."""
    seps = (",", ":") if indent is None else (",", ": ")
    return json.dumps(encode(obj), sort_keys=True, separators=seps, indent=indent,
                      allow_nan=False)


def loads(text: str, *, where: str = "config") -> Any:
    """Config objects from `dumps` output (ConfigError on bad JSON or unknown classes)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{where}: not JSON ({e})") from None
    return decode(value, where=where)
