"""Reports as dataclasses: every key declared once, with its unit and meaning.

    @reportclass
    class Speed(Report):
        wall_s: float = fact("the replay loop's wall time", "s")
        path: str = fact('"compiled" or "python"')

    r = Speed(wall_s=1.5, path="compiled")
    r["wall_s"], r.get("path"), "wall_s" in r, list(r.keys())  # read as a mapping
    json.dumps(r.to_json())                                      # plain JSON values, in field order
    print(Speed.doc_table())                                         # key | unit | meaning, in markdown

Why a Mapping: the reports (the run summary, the replay report, compare's result, the benchmarks' results)
were plain dicts, indexed by key in the CLI, the formatters, the benchmarks and the tests; a Report keeps
that public dict interface (``r["key"]``, ``get``, ``in``, ``keys``, ``items``) while its keys are now
declared fields, so a key added without a declaration fails (``r["new"] = ...`` raises KeyError) and
docs/FORMATS.md's tables are generated from the declarations (``python -m teleop.report docs/FORMATS.md``).

``@reportclass`` is ``@dataclass(kw_only=True, eq=False)``: keyword fields (so an optional one may sit anywhere
in the order) and the Mapping's equality (a report equals a dict of the same items, as the dicts did).

A field left at OMIT (``fact(..., optional=True)``) is absent: not a key, not in to_json() (the dicts
had such keys only sometimes, e.g. the summary's ``record`` without a run folder); its doc says when. A field
declared with ``json=False`` is a key but is left out of to_json() unless asked (``to_json(include=("per_tick",))``).
A field's JSON key is its name unless declared (``key="p99.9"``).

This module is core: stdlib and numpy only.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["OMIT", "Report", "fact", "regenerate", "reportclass", "to_plain"]


class _Omitted:
    """The value of an absent field."""

    def __repr__(self) -> str:
        return "OMIT"

    def __bool__(self) -> bool:
        return False


OMIT = _Omitted()


def fact(doc: str, unit: str | None = None, default=dataclasses.MISSING, *, factory=dataclasses.MISSING,
         optional: bool = False, key: str | None = None, json: bool = True):
    """A report field: ``dataclasses.field`` with its doc and unit in the metadata.

    Args:
        doc: what the value means (a sentence; the table's "meaning").
        unit: its unit ("s", "m", "us", ...), None for none.
        default / factory: as dataclasses.field's default / default_factory.
        optional: absent unless set (default OMIT).
        key: the JSON key when it is not the field's name (e.g. "p99.9").
        json: False: left out of to_json() unless asked by name.
    """
    if optional:
        default = OMIT
    meta = {"doc": doc, "unit": unit, "key": key, "json": json, "optional": optional}
    return dataclasses.field(default=default, default_factory=factory, metadata=meta)


def reportclass(cls):
    """The reports' dataclass decorator: keyword-only fields, and equality as a Mapping (Report's). A field may
    not take the name of a method (``keys``, ``get``, ``to_json``, ...): it would hide it."""
    cls = dataclasses.dataclass(kw_only=True, eq=False)(cls)
    taken = [f.name for f in dataclasses.fields(cls) if hasattr(Report, f.name)]
    if taken:
        raise TypeError(f"{cls.__name__}: field names {taken} would hide Report's methods")
    return cls


def to_plain(v):
    """A JSON-able value of v: Reports and mappings as dicts, sequences and arrays as lists, numpy scalars
    as Python ones, paths as strings; anything else as it is (e.g. a dict that holds a report somewhere)."""
    if isinstance(v, Report):
        return v.to_json()
    if isinstance(v, Mapping):
        return {k: to_plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return v


class Report(Mapping):
    """The base of a report dataclass (declare its fields with ``fact``). Reads as a read-mostly Mapping of
    its JSON keys; ``r[key] = v`` sets a declared key only."""

    @classmethod
    def _key_names(cls) -> dict:
        d = cls.__dict__.get("_keys_cache")
        if d is None:
            d = {(f.metadata.get("key") or f.name): f.name for f in dataclasses.fields(cls)}
            cls._keys_cache = d
        return d

    def __getitem__(self, key):
        name = self._key_names().get(key)
        v = OMIT if name is None else getattr(self, name)
        if v is OMIT:
            raise KeyError(key)
        return v

    def __setitem__(self, key, value) -> None:
        name = self._key_names().get(key)
        if name is None:
            raise KeyError(f"{key!r} is not a declared key of {type(self).__name__}: declare it as a field "
                           "(teleop.report.fact) first")
        setattr(self, name, value)

    def __iter__(self):
        return (k for k, n in self._key_names().items() if getattr(self, n) is not OMIT)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def setdefault(self, key, default=None):
        """dict.setdefault for a declared key."""
        if key not in self:
            self[key] = default
        return self[key]

    def to_json(self, include=()) -> dict:
        """A plain JSON-able dict, its keys in field order (absent fields left out; ``json=False`` fields
        only when named in ``include``)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is OMIT or not (f.metadata.get("json", True) or f.name in include):
                continue
            out[f.metadata.get("key") or f.name] = to_plain(v)
        return out

    @classmethod
    def doc_rows(cls, prefix: str = "", unit: str = "") -> list[tuple[str, str, str]]:
        """(key, unit, meaning) of every declared field, nested Reports expanded as ``parent.child`` (a list
        of Reports as ``parent[].child``; a child without a unit has its parent's; an optional key marked so)."""
        hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
        out = []
        for f in dataclasses.fields(cls):
            m = f.metadata
            key = prefix + (m.get("key") or f.name)  # the children's prefix: without the optional mark
            doc = m.get("doc", "") + ("" if m.get("json", True) else " (not in the JSON unless asked)")
            u = m.get("unit") or unit
            out.append((key + (" (optional)" if m.get("optional") else ""), u, doc))
            sub, many = _nested(hints.get(f.name))
            if sub is not None:
                out += sub.doc_rows(key + ("[]." if many else "."), u)
        return out

    @classmethod
    def doc_table(cls) -> str:
        """The markdown table of doc_rows(): key | unit | meaning."""
        lines = ["| key | unit | meaning |", "|---|---|---|"]
        for k, u, d in cls.doc_rows():
            key, mark = k.split(" ", 1) if " " in k else (k, "")
            lines.append("| `%s`%s | %s | %s |" % (key, " " + mark if mark else "", u, d.replace("|", "\\|")))
        return "\n".join(lines)


def _nested(hint) -> tuple[type | None, bool]:
    """(the Report class inside a field's type, whether it is a list of them)."""
    if isinstance(hint, type) and issubclass(hint, Report):
        return hint, False
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for a in typing.get_args(hint):
            sub, many = _nested(a)
            if sub is not None:
                return sub, many
    if origin is list:
        args = typing.get_args(hint)
        if args and _nested(args[0])[0] is not None:
            return _nested(args[0])[0], True
    return None, False


# ------------------------------------------------------------------------------ generated docs
BEGIN = re.compile(r"<!-- generated by teleop\.report: ([\w.]+) -->\n.*?<!-- end generated -->", re.S)


def _report_class(dotted: str) -> type:
    module, _, name = dotted.rpartition(".")
    cls = getattr(importlib.import_module(module), name)  # the document names the class (a higher layer)
    if not (isinstance(cls, type) and issubclass(cls, Report)):
        raise TypeError(f"{dotted} is not a teleop.report.Report")
    return cls


def regenerate(text: str) -> str:
    """text with every ``<!-- generated by teleop.report: module.Class -->`` ... ``<!-- end generated -->``
    block replaced by that class's doc_table()."""
    return BEGIN.sub(lambda m: f"<!-- generated by teleop.report: {m[1]} -->\n"
                               f"{_report_class(m[1]).doc_table()}\n<!-- end generated -->", text)


def main(argv=None) -> int:
    """``python -m teleop.report FILE.md [--check]``: rewrite the generated blocks in place (--check: exit 1
    when they are not up to date, writing nothing)."""
    args = list(sys.argv[1:] if argv is None else argv)
    check = "--check" in args
    paths = [a for a in args if a != "--check"]
    if not paths:
        print("usage: python -m teleop.report FILE.md [--check]", file=sys.stderr)
        return 2
    stale = []
    for p in map(Path, paths):
        old = p.read_text()
        new = regenerate(old)
        if new != old:
            stale.append(str(p))
            if not check:
                p.write_text(new)
    if check and stale:
        print("out of date (run python -m teleop.report on them): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # run as teleop.report, not __main__: the reports subclass that module's Report
    from teleop.report import main as _main

    sys.exit(_main())
