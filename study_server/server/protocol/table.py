"""``Table``: a TOML table being read, remembering its key path and which keys were used, so
that every error names the file and the dotted key (``ProtocolError``)."""

from __future__ import annotations

import math
from typing import Any

from study_server.server.protocol.limits import Limit, fmt, limit_text


class ProtocolError(ValueError):
    """A protocol file is malformed; the message is ``file: key: problem``."""


class Table:
    """A TOML table being read: remembers the key path and which keys were used."""

    def __init__(self, file: str, data: dict[str, Any], prefix: str = ""):
        self.file, self.data, self.prefix = file, data, prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, problem: str) -> ProtocolError:
        where = self.key(name) if name else self.prefix.rstrip(".") or "(top level)"
        return ProtocolError(f"{self.file}: {where}: {problem}")

    def get(self, name: str, kind: type | tuple[type, ...], default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise self.fail(name, "missing")
            return default
        value = self.data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # bool is an int subclass in Python; TOML keeps them apart, and so do we.
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            ok, value = True, float(value)
        if not ok:
            names = " or ".join(_type_name(k) for k in kinds)
            raise self.fail(name, f"must be {names}, got {_type_name(type(value))} {value!r}")
        return value

    def number(
        self, name: str, lo: float | None = None, hi: float | Limit | None = None, **kw
    ) -> float:
        value = self.get(name, float, **kw)
        if not math.isfinite(value):  # TOML has nan and inf literals
            raise self.fail(name, f"must be a finite number, got {value}")
        if isinstance(hi, Limit):
            self.at_most(name, value, hi)
            hi = hi.value
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            lo_s = "-inf" if lo is None else fmt(lo)
            hi_s = "inf" if hi is None else fmt(hi)
            raise self.fail(name, f"must be in [{lo_s}, {hi_s}], got {fmt(value)}")
        return value

    def integer(self, name: str, lo: int | None = None, hi: Limit | None = None, **kw) -> int:
        value = self.get(name, int, **kw)
        if lo is not None and value < lo:
            raise self.fail(name, f"must be >= {lo}, got {value}")
        if hi is not None:
            self.at_most(name, value, hi)
        return value

    def at_most(self, name: str, value: float, limit: Limit) -> None:
        if value > limit.value:
            got = fmt(value)
            raise self.fail(name, f"must be <= {limit_text(limit)} ({limit.protects}), got {got}")

    def sub(self, name: str) -> Table:
        return Table(self.file, self.get(name, dict), f"{self.key(name)}.")

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], f"unknown key (allowed: {', '.join(sorted(self.used))})")


def _type_name(t: type) -> str:
    return {
        str: "a string",
        int: "an integer",
        float: "a number",
        bool: "a boolean",
        dict: "a table",
        list: "an array",
    }.get(t, t.__name__)
