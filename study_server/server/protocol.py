"""The study protocol: a TOML file (`protocols/*.toml`) turned into frozen dataclasses.

Everything is validated on load (types, ranges, unknown and missing keys, files that must exist);
every error names the file, the dotted key and the problem, e.g.
``protocols/x.toml: conditions.emp.alpha: must be in [0, 1], got 1.5``.

File layout (see ``protocols/ave_lunar_lander.toml`` for the full study)::

    name = "ave_lunar_lander"          # free text, stored with every participant
    title = "Lunar Lander study"       # optional: the browser tab's title (default: name)
    seed = 2020                        # root of every per-participant seed
    labels = ["A", "B"]                # neutral copilot names, by block position
    counterbalance = "abba"            # AB / BA orders, balanced on completed participants
    pause_s = 1.5                      # minimum break between episodes

    [texts]                            # Markdown files, relative to the repository root
    consent = "web_assets/consent.md"
    instructions = "web_assets/instructions.md"
    debrief = "web_assets/debrief.md"

    [practice]                         # solo episodes (no copilot)
    episodes = 25
    max_steps = 500

    [condition_block]                  # one block per condition, in the participant's order
    episodes = 50
    max_steps = 500

    [empowerment]
    n_rollouts = 10
    horizon = 5

    [conditions.emp]                   # table order = the order "AB" refers to
    c_emp = 0.001
    estimator = "pooled"               # "pooled" (paper-literal) or "trace"
    alpha = 0.8                        # pilot tolerance while a key is held
    alpha_idle = 0.0                   # ... while no key is held
    checkpoint = "checkpoints/copilot_laggy_emp.pt"
    finetune = true
    finetune_budget_s = 2.0            # wall-clock budget of fine-tuning per episode

    [survey]
    scale = 7
    anchors = ["strongly disagree", "strongly agree"]
    counterbalance_comparison = true   # optional (default true): see Protocol.survey_items
    [[survey.per_copilot]]             # asked once for each copilot
    id = "control"
    text = "I had sufficient control over the lander's movement."
    [[survey.comparison]]              # asked once; {condition} is replaced by its label
    id = "prefer"
    text = "I preferred the assistance from copilot {emp} to copilot {noemp}."

Relative paths (texts, checkpoints) resolve against the repository root, which is the protocol
file's parent's parent (``protocols/x.toml`` -> ``.``) unless ``root`` is given; a copy of a
protocol stored beside participant data is loaded with ``root=`` the repository.
"""

from __future__ import annotations

import hashlib
import string
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from study_server.copilot.episode import ControlSpec
from study_server.lander.empowerment import ESTIMATORS, EmpowermentConfig

COUNTERBALANCE = ("abba",)
TEXT_KEYS = ("consent", "instructions", "debrief")


class ProtocolError(ValueError):
    """A protocol file is malformed; the message is ``file: key: problem``."""


@dataclass(frozen=True)
class ConditionSpec:
    """One copilot condition."""

    name: str
    c_emp: float
    estimator: str
    alpha: float
    alpha_idle: float
    checkpoint: Path
    finetune_budget_s: float
    finetune: bool


@dataclass(frozen=True)
class BlockSpec:
    """A run of episodes: the solo practice block or one copilot block."""

    kind: Literal["practice", "condition"]
    episodes: int
    max_steps: int


@dataclass(frozen=True)
class SurveyItem:
    """One Likert item. ``about`` is the copilot label the item is asked about (None: general);
    ``reversed``: a comparison item shown with its two copilots swapped (``reverse_slots``)."""

    id: str
    text: str
    scale: int = 7
    about: str | None = None
    anchors: tuple[str, str] = ("strongly disagree", "strongly agree")
    reversed: bool = False


def slots(text: str) -> list[str]:
    """The ``{condition}`` slots of a template, in reading order."""
    return [f for _, f, _, _ in string.Formatter().parse(text) if f]


def reverse_slots(text: str) -> str:
    """The template with its two condition slots swapped: "{emp} to {noemp}" -> "{noemp} to
    {emp}" (the protocol checks that every comparison template names two conditions once)."""
    first, second = slots(text)[:2]
    swap = {first: second, second: first}
    out = []
    for literal, name, spec, conv in string.Formatter().parse(text):
        out.append(literal.replace("{", "{{").replace("}", "}}"))
        if name is not None:
            out.append("{" + swap.get(name, name) + (f"!{conv}" if conv else ""))
            out.append((f":{spec}" if spec else "") + "}")
    return "".join(out)


@dataclass(frozen=True)
class Protocol:
    """A validated protocol; ``text`` holds the exact file contents, ``sha256`` their hash."""

    name: str
    path: Path
    sha256: str
    text: str
    practice: BlockSpec
    conditions: dict[str, ConditionSpec]
    condition_block: BlockSpec
    labels: tuple[str, ...]
    counterbalance: str
    pause_s: float
    texts: dict[str, str]
    survey_per_copilot: tuple[SurveyItem, ...]
    survey_comparison: tuple[SurveyItem, ...]
    empowerment: EmpowermentConfig  # the rollouts; each condition names its estimator
    seed: int
    root: Path = field(default=Path("."))
    title: str = ""  # the browser tab's title ("" = the name)
    # Half the participants read every comparison item with its copilots swapped
    # (ParticipantRecord.comparison_reversed); False: everyone reads them as written.
    counterbalance_comparison: bool = True

    @property
    def page_title(self) -> str:
        return self.title or self.name

    @property
    def condition_names(self) -> tuple[str, ...]:
        """Condition names in file order (the order "AB" means)."""
        return tuple(self.conditions)

    def control(self, condition: str) -> ControlSpec:
        """How ``condition``'s copilot shares control and is rewarded (with or without a bonus)."""
        cond = self.conditions[condition]
        return ControlSpec(
            alpha=cond.alpha,
            alpha_idle=cond.alpha_idle,
            c_emp=cond.c_emp,
            empowerment=replace(self.empowerment, estimator=cond.estimator),
        )

    def orders(self) -> tuple[tuple[str, ...], ...]:
        """The condition orders counterbalancing chooses from (AB, BA for "abba")."""
        names = self.condition_names
        return (names, tuple(reversed(names)))

    def survey_items(
        self, labels: dict[str, str], comparison_reversed: bool = False
    ) -> tuple[SurveyItem, ...]:
        """The survey a participant sees, given their ``labels`` (condition -> neutral name) and
        the direction of their comparison items (``ParticipantRecord.comparison_reversed``).

        Per-copilot items are repeated for each copilot in label order with ids
        ``"<label>.<item id>"`` and ``about=<label>``; comparison items get their ``{condition}``
        slots filled with labels, so the answer always means the same thing about the conditions
        whichever label a participant saw. Reversed, a comparison item's two slots are swapped
        ("copilot {noemp} to copilot {emp}"; same id, ``reversed=True``): its answer a on a
        scale of k then means what k + 1 - a means as written (``analysis.tables`` maps it).
        """
        items: list[SurveyItem] = []
        by_label = sorted(labels.items(), key=lambda kv: self.labels.index(kv[1]))
        for _, label in by_label:
            for it in self.survey_per_copilot:
                items.append(SurveyItem(f"{label}.{it.id}", it.text, it.scale, label, it.anchors))
        for it in self.survey_comparison:
            template = reverse_slots(it.text) if comparison_reversed else it.text
            text = template.format(**labels)
            items.append(
                SurveyItem(it.id, text, it.scale, None, it.anchors, reversed=comparison_reversed)
            )
        return tuple(items)


class _Table:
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

    def number(self, name: str, lo: float | None = None, hi: float | None = None, **kw) -> float:
        value = self.get(name, float, **kw)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            lo_s = "-inf" if lo is None else _fmt(lo)
            hi_s = "inf" if hi is None else _fmt(hi)
            raise self.fail(name, f"must be in [{lo_s}, {hi_s}], got {_fmt(value)}")
        return value

    def integer(self, name: str, lo: int | None = None, **kw) -> int:
        value = self.get(name, int, **kw)
        if lo is not None and value < lo:
            raise self.fail(name, f"must be >= {lo}, got {value}")
        return value

    def sub(self, name: str) -> _Table:
        return _Table(self.file, self.get(name, dict), f"{self.key(name)}.")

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


def _fmt(x: float) -> str:
    return f"{x:g}"


def default_root(path: Path) -> Path:
    """The directory relative paths resolve against: the protocol file's parent's parent."""
    return path.resolve().parent.parent


def load_protocol(
    path: str | Path, *, check_files: bool = True, root: str | Path | None = None
) -> Protocol:
    """Read and validate a protocol file.

    ``check_files=False`` skips the existence checks of checkpoints (texts must still load when
    they exist; missing texts become empty strings) so that parsing can be tested without
    trained copilots. ``root`` overrides the directory relative paths resolve against.
    """
    path = Path(path)
    file = str(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ProtocolError(f"{file}: cannot read: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError as e:
        raise ProtocolError(f"{file}: not UTF-8: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ProtocolError(f"{file}: TOML syntax error: {e}") from None
    base = Path(root) if root is not None else default_root(path)

    top = _Table(file, data)
    name = top.get("name", str)
    if not name.strip():
        raise top.fail("name", "must not be empty")
    title = top.get("title", str, default="").strip()
    seed = top.integer("seed", lo=0)
    pause_s = top.number("pause_s", lo=0.0)
    counterbalance = top.get("counterbalance", str)
    if counterbalance not in COUNTERBALANCE:
        raise top.fail("counterbalance", f"must be one of {COUNTERBALANCE}, got {counterbalance!r}")

    labels_raw = top.get("labels", list)
    for i, lab in enumerate(labels_raw):
        if not isinstance(lab, str) or not lab.strip():
            raise top.fail("labels", f"item {i} must be a non-empty string, got {lab!r}")
    if len(set(labels_raw)) != len(labels_raw):
        raise top.fail("labels", f"must be unique, got {labels_raw!r}")
    labels = tuple(labels_raw)

    texts_t = top.sub("texts")
    texts: dict[str, str] = {}
    for key in TEXT_KEYS:
        rel = texts_t.get(key, str)
        p = base / rel
        if p.is_file():
            texts[key] = p.read_text(encoding="utf-8")
        elif check_files:
            raise texts_t.fail(key, f"file not found: {p}")
        else:
            texts[key] = ""
    texts_t.done()

    practice = _block(top.sub("practice"), "practice")
    condition_block = _block(top.sub("condition_block"), "condition")

    emp_t = top.sub("empowerment")
    empowerment = EmpowermentConfig(
        n_rollouts=emp_t.integer("n_rollouts", lo=2),
        horizon=emp_t.integer("horizon", 1),
        settled_velocity_iterations=emp_t.integer(
            "settled_velocity_iterations", 1, default=EmpowermentConfig.settled_velocity_iterations
        ),
    )
    emp_t.done()

    cond_t = top.sub("conditions")
    conditions: dict[str, ConditionSpec] = {}
    for cname in list(cond_t.data):
        conditions[cname] = _condition(cond_t.sub(cname), cname, base, check_files)
    if len(conditions) != 2:
        raise cond_t.fail("", f"'abba' needs exactly 2 conditions, got {len(conditions)}")
    if len(labels) != len(conditions):
        raise top.fail(
            "labels", f"needs one label per condition ({len(conditions)}), got {labels!r}"
        )

    survey_t = top.sub("survey")
    scale = survey_t.integer("scale", lo=2)
    anchors_raw = survey_t.get("anchors", list, default=["strongly disagree", "strongly agree"])
    if len(anchors_raw) != 2 or not all(isinstance(a, str) for a in anchors_raw):
        raise survey_t.fail("anchors", f"must be two strings (low, high), got {anchors_raw!r}")
    anchors = (anchors_raw[0], anchors_raw[1])
    counterbalance_comparison = survey_t.get("counterbalance_comparison", bool, default=True)
    per_copilot = _items(survey_t, "per_copilot", scale, anchors, conditions)
    comparison = _items(survey_t, "comparison", scale, anchors, conditions)
    if counterbalance_comparison:
        for i, it in enumerate(comparison):
            named = slots(it.text)
            if len(named) != 2 or len(set(named)) != 2:
                a, b = conditions
                raise ProtocolError(
                    f"{file}: survey.comparison[{i}].text: counterbalance_comparison swaps its "
                    f"two copilots, so it must name two conditions once each (e.g. "
                    f"'copilot {{{a}}} to copilot {{{b}}}'), got {named}"
                )
    ids = [it.id for it in per_copilot + comparison]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise survey_t.fail("", f"item ids must be unique, duplicated: {', '.join(dup)}")
    survey_t.done()
    top.done()

    return Protocol(
        name=name,
        path=path,
        sha256=hashlib.sha256(raw).hexdigest(),
        text=text,
        practice=practice,
        conditions=conditions,
        condition_block=condition_block,
        labels=labels,
        counterbalance=counterbalance,
        pause_s=pause_s,
        texts=texts,
        survey_per_copilot=per_copilot,
        survey_comparison=comparison,
        empowerment=empowerment,
        seed=seed,
        root=base,
        title=title,
        counterbalance_comparison=counterbalance_comparison,
    )


def _block(t: _Table, kind: Literal["practice", "condition"]) -> BlockSpec:
    block = BlockSpec(kind, t.integer("episodes", lo=1), t.integer("max_steps", lo=1))
    t.done()
    return block


def _condition(t: _Table, name: str, base: Path, check_files: bool) -> ConditionSpec:
    estimator = t.get("estimator", str)
    if estimator not in ESTIMATORS:
        raise t.fail("estimator", f"must be one of {ESTIMATORS}, got {estimator!r}")
    rel = t.get("checkpoint", str)
    checkpoint = base / rel
    if check_files and not checkpoint.is_file():
        raise t.fail("checkpoint", f"file not found: {checkpoint} (train the copilot first)")
    spec = ConditionSpec(
        name=name,
        c_emp=t.number("c_emp", lo=0.0),
        estimator=estimator,
        alpha=t.number("alpha", 0.0, 1.0),
        alpha_idle=t.number("alpha_idle", 0.0, 1.0),
        checkpoint=checkpoint,
        finetune_budget_s=t.number("finetune_budget_s", lo=0.0),
        finetune=t.get("finetune", bool),
    )
    t.done()
    return spec


def _items(
    survey_t: _Table,
    key: str,
    scale: int,
    anchors: tuple[str, str],
    conditions: dict[str, ConditionSpec],
) -> tuple[SurveyItem, ...]:
    raw = survey_t.get(key, list)
    items = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict):
            raise survey_t.fail(key, f"item {i} must be a table, got {entry!r}")
        t = _Table(survey_t.file, entry, f"{survey_t.key(key)}[{i}].")
        item_id = t.get("id", str)
        if not item_id or not all(c.isalnum() or c in "_-" for c in item_id):
            raise t.fail("id", f"must be a non-empty word (letters, digits, _ -), got {item_id!r}")
        text = t.get("text", str)
        used = {f for _, f, _, _ in string.Formatter().parse(text) if f is not None}
        if key == "per_copilot" and used:
            raise t.fail("text", f"per-copilot items take no {{slots}}, got {sorted(used)}")
        unknown = used - set(conditions)
        if unknown:
            raise t.fail("text", f"unknown condition slot(s) {sorted(unknown)}")
        t.done()
        items.append(SurveyItem(item_id, text, scale, None, anchors))
    if not items:
        raise survey_t.fail(key, "needs at least one item")
    return tuple(items)
