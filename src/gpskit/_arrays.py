"""(Nested) dataclasses of arrays as nested dicts of arrays and back, for pickle-free checkpoints:
:func:`from_tree` rebuilds what :func:`to_tree` stores from the fields' type annotations. A field is
stored by its kind:

* a dataclass: its own fields, as a nested dict;
* an object with ``to_arrays()``: that, loaded by its class's ``from_arrays`` (else as a dataclass);
* an object with ``state_dict()``/``load_state_dict()`` (the mixture priors): its state dict;
* a list: each element not None under ``pattern.format(i)`` (default ``NAME{}``; ``cond{}/controller``
  files it in a per-condition dict); every list of one dataclass loads as long as the longest, None where nothing was stored;
* anything else as it is. None is not stored (a field with a default loads as its default).

``field(metadata=stored_as("cond{}"))`` gives a field another key than its name.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import types
import typing

import numpy as np


def stored_as(pattern: str) -> dict:
    """Field metadata: store the field under ``pattern`` (a list's with ``{}`` for the index)."""
    return {"key": pattern}


def _pattern(f: dataclasses.Field, is_list: bool) -> str:
    return f.metadata.get("key", f"{f.name}{{}}" if is_list else f.name)


def _value_tree(value):
    if hasattr(value, "to_arrays"):
        return value.to_arrays()
    if dataclasses.is_dataclass(value):
        return to_tree(value)
    if hasattr(value, "state_dict") and hasattr(value, "load_state_dict"):
        return value.state_dict()
    return value


def _put(tree: dict, path: str, value) -> None:
    *parents, last = path.split("/")
    node = tree
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value


def _get(tree: dict, path: str):
    node = tree
    for p in path.split("/"):
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return node


def to_tree(obj) -> dict:
    """The fields of dataclass ``obj`` as a nested dict of arrays (see the module docstring)."""
    tree: dict = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, list):
            for i, v in enumerate(value):
                if v is not None:
                    _put(tree, _pattern(f, True).format(i), _value_tree(v))
        elif value is not None:
            _put(tree, _pattern(f, False), _value_tree(value))
    return tree


def _hint(cls, f: dataclasses.Field):
    """The field's annotation evaluated in its class's module (``from __future__ import annotations``)."""
    if not isinstance(f.type, str):
        return f.type
    owner = next(c for c in cls.__mro__ if f.name in vars(c).get("__annotations__", {}))
    try:
        return eval(f.type, vars(sys.modules[owner.__module__]))    # what typing.get_type_hints does
    except NameError as err:
        raise TypeError(f"{cls.__name__}.{f.name}: cannot resolve its type {f.type!r} ({err}); "
                        "give it a loader") from None


def _strip_optional(hint):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _load_value(hint, tree, where: str):
    hint = _strip_optional(hint)
    if hint in (int, float, bool):
        return hint(np.asarray(tree))
    if hint is np.ndarray:
        return np.asarray(tree)
    if isinstance(hint, type) and hasattr(hint, "from_arrays"):
        return hint.from_arrays(tree)
    if dataclasses.is_dataclass(hint):
        return from_tree(hint, tree, where=where)
    if isinstance(hint, type) and hasattr(hint, "load_state_dict"):
        return hint().load_state_dict(tree)
    if typing.get_origin(hint) is dict or hint is dict:
        return dict(tree)
    raise TypeError(f"{where}: cannot load a field of type {hint!r}")


def _indexes(tree: dict, pattern: str) -> list[int]:
    """The indexes ``i`` for which ``pattern.format(i)`` is stored in ``tree``."""
    regex = re.compile(re.escape(pattern.partition("/")[0]).replace(re.escape("{}"), r"(\d+)"))
    matches = (regex.fullmatch(name) for name in tree)
    return [int(m.group(1)) for m in matches if m and _get(tree, pattern.format(m.group(1))) is not None]


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def from_tree(cls, tree: dict, loaders: dict | None = None, where: str = ""):
    """Rebuild dataclass ``cls`` from :func:`to_tree`'s form. ``loaders``: {field name: function
    of its stored tree} for fields whose type alone does not say how to load them. A required
    field whose key is missing raises ``KeyError`` naming the key."""
    loaders = loaders or {}
    where = where or cls.__name__
    lists, kwargs = {}, {}
    for f in dataclasses.fields(cls):
        load = loaders.get(f.name)
        hint = None if load is not None else _hint(cls, f)
        if typing.get_origin(hint) is list:
            lists[f.name] = (f, typing.get_args(hint)[0])
            continue
        stored = _get(tree, _pattern(f, False))
        if stored is None:
            if _required(f):
                if _strip_optional(hint) is hint and load is None:
                    raise KeyError(f"{where}: {_pattern(f, False)}")
                kwargs[f.name] = None
            continue
        kwargs[f.name] = load(stored) if load is not None else _load_value(hint, stored, f"{where}.{f.name}")
    n = max([i + 1 for f, _ in lists.values() for i in _indexes(tree, _pattern(f, True))], default=0)
    for name, (f, element) in lists.items():
        pattern = _pattern(f, True)
        if _required(f) and n == 0:
            raise KeyError(f"{where}: {pattern.format(0)}")
        values = []
        for i in range(n):
            v = _get(tree, pattern.format(i))
            if v is None and _strip_optional(element) is element:
                raise KeyError(f"{where}: {pattern.format(i)}")
            values.append(None if v is None else _load_value(element, v, f"{where}.{name}[{i}]"))
        kwargs[name] = values
    return cls(**kwargs)
