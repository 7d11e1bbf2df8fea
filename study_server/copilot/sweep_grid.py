"""The grid file of ``study-server sweep``: one TOML file whose lists expand to the trainings.

    [base]                       # pretrain settings every training shares
    episodes = 500
    eval_every = 50
    [grid]                       # lists: the sweep is their cartesian product
    pilot = ["laggy", "noisy"]
    seed = [0, 1, 2, 3]
    c_emp = [0.0, 0.001]

``[[grid]]`` (an array of such tables) sweeps their union, each with the same ``[base]``. The
original code's switches (``PretrainConfig.original``, ``study_server.original_modes``) are
dotted keys, ``original.rollouts = ["shadow", "in_place_original"]``, in either table.

Keys are ``PretrainConfig`` field names (``pretrain``'s flags with ``_`` for ``-``), checked
against the field's type (a Literal's choices, integer, number, string, boolean) and, for the
numbers with a natural range, that range. A key stands in ``[base]`` or in ``[grid]``, not both.
Trainings come in product order, the last ``[grid]`` key varying fastest. Relative paths
(``full_pilot``) are relative to the current directory, as on the command line; ``{seed}`` in
``full_pilot`` is each training's seed (``full_pilot_s{seed}.pt``: one full pilot per seed, as
the original trained). ``out``,
``quiet`` and ``resume_file`` belong to the sweep, not to the file (see ``NOT_IN_GRID``);
``save_every`` is how often each training saves its state to go on from if killed.

Every problem is one line naming the file and the key, e.g.
``sweep.toml: grid.seed: item 2 must be an integer, got a string 'x'``.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
import types
import typing
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Literal

from study_server.copilot.train import PretrainConfig

# Fields a grid may not set, and why.
NOT_IN_GRID = {
    "out": "the sweep names each checkpoint itself, under --out",
    "quiet": "sweep trainings are always quiet",
    "resume_file": "each training saves its state beside its checkpoint; save_every: how often",
}
# Inclusive (low, high) bounds of the numeric fields that have one.
BOUNDS: dict[str, tuple[float | None, float | None]] = {
    "seed": (0, None),
    "episodes": (1, None),
    "c_emp": (0, None),
    "alpha": (0, 1),
    "max_steps": (1, None),
    "steps": (1, None),
    "lr": (0, None),
    "learning_starts": (0, None),
    "n_rollouts": (1, None),
    "horizon": (1, None),
    "settled_velocity_iterations": (1, None),
    "eval_every": (0, None),
    "eval_episodes": (1, None),
    "checkpoint_every": (1, None),
    "original.full_pilot_epsilon": (0, 1),
}
TABLES = ("base", "grid")


class GridError(ValueError):
    """A grid file that cannot be swept; the message is one line naming the file and key."""


def _field_types() -> tuple[dict[str, Any], dict[str, Any]]:
    """The settable keys and their types (a nested dataclass's fields as ``outer.inner``), and
    the nested dataclass fields by name."""
    hints = typing.get_type_hints(PretrainConfig)
    out: dict[str, Any] = {}
    nested: dict[str, Any] = {}
    for f in fields(PretrainConfig):
        if f.name in NOT_IN_GRID:
            continue
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            nested[f.name] = hint
            sub = typing.get_type_hints(hint)
            out.update({f"{f.name}.{g.name}": sub[g.name] for g in fields(hint)})
        else:
            out[f.name] = hint
    return out, nested


def _kind(hint: Any) -> Any:
    """The type a TOML value must have for ``hint`` (``X | None`` -> X: TOML has no null)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        (inner,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return inner
    return hint


def _type_name(value: Any) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean"}
    return names.get(type(value), {list: "an array", dict: "a table"}.get(type(value), "a value"))


def _fmt(x: float) -> str:
    return f"{x:g}"


def check_value(name: str, value: Any, hint: Any) -> Any:
    """``value`` as field ``name`` (of type ``hint``) takes it; ValueError says what is wrong."""
    kind = _kind(hint)
    if typing.get_origin(kind) is Literal:
        choices = typing.get_args(kind)
        if value not in choices or isinstance(value, bool):
            raise ValueError(f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    # bool is an int subclass in Python; TOML keeps them apart, and so do we.
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if kind is float and (is_int or isinstance(value, float)):
        value = float(value)  # 0 and 0.0 are one training (and one cache key)
    elif kind is int and is_int:
        pass
    elif kind in (str, bool) and isinstance(value, kind):
        return value
    else:
        want = {int: "an integer", float: "a number", str: "a string", bool: "a boolean"}[kind]
        raise ValueError(f"must be {want}, got {_type_name(value)} {value!r}")
    lo, hi = BOUNDS.get(name, (None, None))
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        lo_s = "-inf" if lo is None else _fmt(lo)
        hi_s = "inf" if hi is None else _fmt(hi)
        raise ValueError(f"must be in [{lo_s}, {hi_s}], got {_fmt(value)}")
    return value


def _unknown(file: str, where: str, key: str, allowed) -> GridError:
    if key in NOT_IN_GRID:
        return GridError(f"{file}: {where}{key}: not a grid setting ({NOT_IN_GRID[key]})")
    hint = key.replace("-", "_")
    if hint != key and hint in allowed:
        return GridError(f"{file}: {where}{key}: unknown key (did you mean {hint}?)")
    return GridError(f"{file}: {where}{key}: unknown key (allowed: {', '.join(allowed)})")


def _flatten(raw: dict[str, Any], nested: dict[str, Any]) -> dict[str, Any]:
    """A table's keys, a nested dataclass's table (``original = {...}``, or TOML's dotted
    ``original.rollouts``) as dotted keys."""
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key in nested and isinstance(value, dict):
            out.update({f"{key}.{sub}": v for sub, v in value.items()})
        else:
            out[key] = value
    return out


def _config(values: dict[str, Any]) -> PretrainConfig:
    """A PretrainConfig from checked values, dotted keys set on their nested dataclass."""
    flat = {k: v for k, v in values.items() if "." not in k}
    subs: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        if "." in key:
            outer, inner = key.split(".", 1)
            subs.setdefault(outer, {})[inner] = value
    cfg = replace(PretrainConfig(quiet=True), **flat)
    cfg = replace(cfg, **{k: replace(getattr(cfg, k), **v) for k, v in subs.items()})
    return replace(cfg, full_pilot=per_seed(cfg.full_pilot, cfg.seed))


def per_seed(path: str, seed: int) -> str:
    """``path`` with ``{seed}`` replaced by ``seed`` (one full pilot per seed)."""
    return path.replace("{seed}", str(seed))


def _axes(raw: dict[str, Any], where: str, base: dict, types_: dict) -> dict[str, list[Any]]:
    axes: dict[str, list[Any]] = {}
    for key, values in raw.items():
        at = f"{where}.{key}"
        if key in base:
            raise GridError(f"{at}: also set in [base] (a key is fixed or swept, not both)")
        if not isinstance(values, list) or not values:
            raise GridError(f"{at}: must be a non-empty array, got {values!r}")
        checked = []
        for i, value in enumerate(values, 1):
            try:
                checked.append(check_value(key, value, types_[key]))
            except ValueError as e:
                raise GridError(f"{at}: item {i} {e}") from None
        if len(set(checked)) != len(checked):
            raise GridError(f"{at}: has a value twice: {values!r}")
        axes[key] = checked
    return axes


def parse_grid(data: dict[str, Any], file: str) -> list[PretrainConfig]:
    """The trainings of a grid file's parsed TOML ``data`` (``file`` names it in errors).

    ``[grid]`` is one table of lists, or ``[[grid]]`` several: the trainings of each in turn
    (their union; a training two of them name is trained once, as the sweep keys it).
    """
    for name in data:
        if name not in TABLES:
            raise GridError(f"{file}: {name}: unknown table (allowed: {', '.join(TABLES)})")
    types_, nested = _field_types()
    raw_base = data.get("base", {})
    if not isinstance(raw_base, dict):
        raise GridError(f"{file}: base: must be a table, got {_type_name(raw_base)} {raw_base!r}")
    raw_grid = data.get("grid", {})
    grids = raw_grid if isinstance(raw_grid, list) and raw_grid else [raw_grid]
    tables = [("base", raw_base)]
    for i, g in enumerate(grids):
        where = "grid" if len(grids) == 1 else f"grid[{i}]"
        if not isinstance(g, dict):
            raise GridError(f"{file}: {where}: must be a table, got {_type_name(g)} {g!r}")
        tables.append((where, g))
    flat = {where: _flatten(raw, nested) for where, raw in tables}
    for where, raw in flat.items():
        for key in raw:
            if key not in types_:
                raise _unknown(file, f"{where}.", key, list(types_))
    base: dict[str, Any] = {}
    for key, value in flat["base"].items():
        try:
            base[key] = check_value(key, value, types_[key])
        except ValueError as e:
            raise GridError(f"{file}: base.{key}: {e}") from None
    out: list[PretrainConfig] = []
    for where, _ in tables[1:]:
        axes = _axes(flat[where], f"{file}: {where}", base, types_)
        for combo in itertools.product(*axes.values()):
            try:
                out.append(_config({**base, **dict(zip(axes, combo, strict=True))}))
            except ValueError as e:  # settings that do not go together (OriginalModes checks)
                raise GridError(f"{file}: {where}: {e}") from None
    return out


def load_grid(path: str | Path) -> list[PretrainConfig]:
    """The trainings of the grid file at ``path``; GridError (one line) if it is not one."""
    file = str(path)
    try:
        text = Path(path).read_bytes().decode()
    except OSError as e:
        raise GridError(f"{file}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise GridError(f"{file}: not UTF-8: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"{file}: TOML syntax error: {e}") from None
    return parse_grid(data, file)
