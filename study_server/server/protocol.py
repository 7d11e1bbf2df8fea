"""The study protocol: a TOML file (`protocols/*.toml`) turned into frozen dataclasses.

Everything is validated on load, so that a bad protocol fails before any participant does:
types, ranges (numbers must be finite; upper bounds are the ``Limit`` constants below, each
saying what it protects), unknown and missing keys, names (condition names and labels are
identifiers; condition names end up in file names), files (texts must be UTF-8; checkpoints
load as a ``COPILOT_OBS_DIM`` -> ``N_ACTIONS`` copilot network with the ``checkpoint_sha256``
the protocol gives, if any). Every error names the file, the dotted key and the problem, e.g.
``protocols/x.toml: conditions.emp.alpha: must be in [0, 1], got 1.5``.

File layout (see ``protocols/ave_lunar_lander.toml`` for the full study)::

    name = "ave_lunar_lander"          # free text, stored with every participant
    title = "Lunar Lander study"       # optional: the browser tab's title (default: name)
    seed = 2020                        # root of every per-participant seed
    labels = ["A", "B"]                # neutral copilot names, by block position
    counterbalance = "abba"            # AB / BA orders, balanced on completed participants
    pause_s = 1.5                      # minimum break between episodes (from the page showing it)
    max_break_s = 1200                 # optional: a longer break ends the session as abandoned
    max_session_s = 14400              # optional: so does a longer whole session
    min_free_mb = 250                  # optional: serve refuses to start with less free space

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

    [original]                         # optional: the original code's behaviours (issue 14)
    allow = true                       # required for any of them (OriginalModes)
    rollouts = "in_place_original"     # a human study of the original's perturbed game

    [conditions.emp]                   # table order = the order "AB" refers to
    c_emp = 0.001
    estimator = "pooled"               # "pooled" (paper-literal) or "trace"
    alpha = 0.8                        # pilot tolerance while a key is held
    alpha_idle = 0.0                   # ... while no key is held
    checkpoint = "checkpoints/copilot_laggy_emp.pt"
    checkpoint_sha256 = "5134..."      # optional: the checkpoint must have this sha256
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

    [quality]                          # optional: what `analyze` leaves out (QualityRules)
    min_fps = 20.0
    max_rtt_p95_ms = 250.0
    max_aborted_episodes = 10
    max_excluded_pct = 20.0

    [device]                           # optional: the device check before consent (device.py)
    min_viewport = [1024, 640]

    [recruitment]                      # optional: the open link /?study=<name> (recruitment.py)
    platform = "prolific"
    completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
    completion_code = "C1A2B3C4"

Relative paths (texts, checkpoints) resolve against the repository root, which is the protocol
file's parent's parent (``protocols/x.toml`` -> ``.``) unless ``root`` is given; a copy of a
protocol stored beside participant data is loaded with ``root=`` the repository. Wherever they
point, texts and checkpoints must lie inside that root, the protocol's own folder or the
study-server project (``PROJECT_ROOT``), symlinks resolved, unless the experimenter allows
other places explicitly (``allow_outside=True``: ``serve --allow-outside-paths``), so that a
protocol cannot show a participant ``/etc/passwd`` as the consent form.
"""

from __future__ import annotations

import hashlib
import math
import re
import string
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

from study_server.copilot.episode import ControlSpec
from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.lander.empowerment import ESTIMATORS, EmpowermentConfig
from study_server.lander.env import N_ACTIONS, VELOCITY_ITERATIONS
from study_server.original_modes import OriginalModes
from study_server.paths import PROJECT
from study_server.server.device import DeviceRules, parse_device
from study_server.server.recruitment import RecruitmentSpec, parse_recruitment

COUNTERBALANCE = ("abba",)
TEXT_KEYS = ("consent", "instructions", "debrief")
# The study-server project: its shipped texts (web_assets/) and copilots (checkpoints/).
PROJECT_ROOT = PROJECT
# Condition names and labels become parts of file names (checkpoints/<condition>_<key>.pt) and
# of the page: plain identifiers only.
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,32}")
SHA256_RE = re.compile(r"[0-9a-f]{64}")


class Limit(NamedTuple):
    """An upper bound on a protocol number and what it protects (shown in errors and --help)."""

    keys: str
    value: float
    protects: str
    unit: str = ""


# Each bound is far above the paper's study (25 + 2 x 50 episodes of up to 500 steps, N = 10
# rollouts of T = 5, c_emp = 0.001, a short pause) and below what breaks a session.
MAX_EPISODES = Limit(
    "practice.episodes, condition_block.episodes",
    10_000,
    "a session builds its whole episode plan at start",  # 1e12 was accepted and ate the memory
)
MAX_STEPS = Limit(
    "practice.max_steps, condition_block.max_steps",
    10_000,  # 200 s of play at 50 Hz
    "an episode's steps are held in memory until it ends",
)
MAX_PAUSE_S = Limit("pause_s", 300.0, "participants wait this long on every break screen", "s")
MAX_FINETUNE_BUDGET_S = Limit(
    "conditions.*.finetune_budget_s",
    60.0,  # the study's 2 s budget: 0.83 s measured (`study-server bench`)
    "the break screen waits for the copilot's fine-tune before the next episode",
    "s",
)
MAX_C_EMP = Limit(
    "conditions.*.c_emp",
    10.0,
    "the top of the paper's c_emp sweep, 1e-5 to 10: beyond it the bonus swamps the task reward",
)
# Measured: N x T = 10 x 5 = 50 rollout steps take 0.7 ms per game step on the 2-core study
# machine, i.e. 14 us each; 500 take about 7 ms, a third of a 50 Hz step.
MAX_N_ROLLOUTS = Limit("empowerment.n_rollouts", 100, "rollouts run on every 50 Hz game step")
MAX_HORIZON = Limit("empowerment.horizon", 50, "rollout steps run on every 50 Hz game step")
MAX_ROLLOUT_STEPS = Limit(
    "empowerment.n_rollouts x empowerment.horizon", 500, "the 20 ms of a 50 Hz game step"
)
MAX_VELOCITY_ITERATIONS = Limit(
    "empowerment.settled_velocity_iterations",
    VELOCITY_ITERATIONS,
    "the stock Box2D iterations; more only cost time on every game step",
)
MAX_SCALE = Limit("survey.scale", 11, "the survey page shows one choice per point")
MAX_TEXT_BYTES = Limit(
    "texts.*", 1_000_000, "the page sends each text whole to the participant's browser", "bytes"
)
MAX_CHECKPOINT_BYTES = Limit(
    "conditions.*.checkpoint",
    16_000_000,
    "each is read whole at every load; a copilot is 0.2 MB",
    "bytes",
)
MAX_MIN_FREE_MB = Limit(
    "min_free_mb", 1_000_000, "serve refuses to start below it: a floor no lab disk holds", "MB"
)
LIMITS = (
    MAX_EPISODES, MAX_STEPS, MAX_PAUSE_S, MAX_FINETUNE_BUDGET_S, MAX_C_EMP, MAX_N_ROLLOUTS,
    MAX_HORIZON, MAX_ROLLOUT_STEPS, MAX_VELOCITY_ITERATIONS, MAX_SCALE, MAX_TEXT_BYTES,
    MAX_CHECKPOINT_BYTES, MAX_MIN_FREE_MB,
)  # fmt: skip


def checks_help() -> str:
    """What loading a protocol checks, limits included, in one paragraph (for --help)."""
    limits = "; ".join(f"{lim.keys} <= {_limit(lim)} ({lim.protects})" for lim in LIMITS)
    return (
        "Checked whole before anyone takes part: finite numbers, identifier names, UTF-8 texts, "
        f"loadable {COPILOT_OBS_DIM} -> {N_ACTIONS} copilot checkpoints (with the "
        "checkpoint_sha256 given), every file inside the project or the protocol's folder, and "
        f"these limits (study_server/server/protocol.py): {limits}."
    )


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
    checkpoint_sha256: str | None = None
    """The sha256 the protocol requires of the checkpoint (optional key; checked on load)."""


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
class QualityRules:
    """The ``[quality]`` table: which episodes and participants ``analyze`` leaves out, each
    listed with its reason. A rule whose measurement an episode lacks (no browser measured it:
    bots, older recordings) does not apply to that episode."""

    min_fps: float = 20.0
    """An episode whose page drew fewer frames per second than this is excluded."""
    max_rtt_p95_ms: float = 250.0
    """An episode whose 95th-percentile server -> page -> server round trip (ms) is longer is
    excluded."""
    max_aborted_episodes: int = 10
    """A participant with more episodes aborted by their page (closed, reloaded, taken over,
    hidden, left for another window) than this is excluded; server restarts do not count."""
    max_excluded_pct: float = 20.0
    """A participant with more than this share (%) of their episodes excluded is excluded."""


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
    allow_outside: bool = False
    """Loaded with ``allow_outside=True``: texts and checkpoints may lie anywhere (a copy of
    this protocol beside participant data must be loaded the same way)."""
    text_paths: dict[str, Path] = field(default_factory=dict)
    """The file each of ``texts`` was read from, by key (a missing one with ``check_files``
    off is left out)."""
    max_break_s: float = 1200.0  # a break longer than this ends the session as abandoned
    max_session_s: float = 14400.0  # so does a session longer than this (from consent, wall time)
    min_free_mb: float = 250.0
    """Free space (MB) the data folder must have: ``serve`` refuses to start and ``participant
    new`` warns below it. The default is about one whole ave_lunar_lander session, every episode
    run to its 500 steps: a bot run of protocols/smoke.toml with max_steps = 500 wrote per
    episode 0.33 MB of rrd, 0.34 MB of transitions (0.09 MB solo) and, per copilot episode,
    0.77 MB of checkpoint and learner state; 25 practice + 100 copilot episodes make 155 MB,
    plus session.rrd (about 33 MB) and its rebuild's temp copy, about 220 MB."""
    quality: QualityRules = field(default_factory=QualityRules)
    title: str = ""  # the browser tab's title ("" = the name)
    # Half the participants read every comparison item with its copilots swapped
    # (ParticipantRecord.comparison_reversed); False: everyone reads them as written.
    counterbalance_comparison: bool = True
    original: OriginalModes = field(default_factory=OriginalModes)
    """The original code's behaviours the copilots run with ([original]; default: none)."""
    device: DeviceRules | None = None  # [device]: the check before consent (None: no check)
    recruitment: RecruitmentSpec | None = None  # [recruitment]: the open link (None: none)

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
            original=self.original,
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
            lo_s = "-inf" if lo is None else _fmt(lo)
            hi_s = "inf" if hi is None else _fmt(hi)
            raise self.fail(name, f"must be in [{lo_s}, {hi_s}], got {_fmt(value)}")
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
            got = _fmt(value)
            raise self.fail(name, f"must be <= {_limit(limit)} ({limit.protects}), got {got}")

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
    return str(x) if isinstance(x, int) else f"{x:g}"


def _limit(lim: Limit) -> str:
    return _fmt(lim.value) + (f" {lim.unit}" if lim.unit else "")


def default_root(path: Path) -> Path:
    """The directory relative paths resolve against: the protocol file's parent's parent."""
    return path.resolve().parent.parent


def load_protocol(
    path: str | Path,
    *,
    check_files: bool = True,
    root: str | Path | None = None,
    allow_outside: bool = False,
) -> Protocol:
    """Read and validate a protocol file.

    ``check_files=False`` skips every check of checkpoints (existence, format, shape, sha256;
    texts must still load when they exist; missing texts become empty strings) so that parsing
    can be tested without trained copilots. ``root`` overrides the directory relative paths
    resolve against. ``allow_outside`` lets texts and checkpoints lie outside the allowed
    folders (module docstring).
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
    places = None if allow_outside else allowed_folders(path, base)

    top = _Table(file, data)
    name = top.get("name", str)
    if not name.strip():
        raise top.fail("name", "must not be empty")
    title = top.get("title", str, default="").strip()
    seed = top.integer("seed", lo=0)
    pause_s = top.number("pause_s", 0.0, MAX_PAUSE_S)
    max_break_s = top.number("max_break_s", lo=1.0, default=Protocol.max_break_s)
    if max_break_s <= pause_s:
        raise top.fail("max_break_s", f"must be longer than pause_s ({_fmt(pause_s)})")
    max_session_s = top.number("max_session_s", lo=1.0, default=Protocol.max_session_s)
    min_free_mb = top.number("min_free_mb", 0.0, MAX_MIN_FREE_MB, default=Protocol.min_free_mb)
    counterbalance = top.get("counterbalance", str)
    if counterbalance not in COUNTERBALANCE:
        raise top.fail("counterbalance", f"must be one of {COUNTERBALANCE}, got {counterbalance!r}")

    labels_raw = top.get("labels", list)
    for i, lab in enumerate(labels_raw):
        if not isinstance(lab, str) or not NAME_RE.fullmatch(lab):
            raise top.fail("labels", f"item {i} must be {_NAME_RULE}, got {lab!r}")
    if len(set(labels_raw)) != len(labels_raw):
        raise top.fail("labels", f"must be unique, got {labels_raw!r}")
    labels = tuple(labels_raw)

    texts_t = top.sub("texts")
    texts: dict[str, str] = {}
    text_paths: dict[str, Path] = {}
    for key in TEXT_KEYS:
        p = _place(texts_t, key, base, places)
        if p.is_file():
            texts[key] = _read_text(texts_t, key, p)
            text_paths[key] = p
        elif check_files:
            raise texts_t.fail(key, f"file not found: {p}")
        else:
            texts[key] = ""
    texts_t.done()

    practice = _block(top.sub("practice"), "practice")
    condition_block = _block(top.sub("condition_block"), "condition")

    emp_t = top.sub("empowerment")
    empowerment = EmpowermentConfig(
        n_rollouts=emp_t.integer("n_rollouts", 2, MAX_N_ROLLOUTS),
        horizon=emp_t.integer("horizon", 1, MAX_HORIZON),
        settled_velocity_iterations=emp_t.integer(
            "settled_velocity_iterations",
            1,
            MAX_VELOCITY_ITERATIONS,
            default=EmpowermentConfig.settled_velocity_iterations,
        ),
    )
    steps = empowerment.n_rollouts * empowerment.horizon
    if steps > MAX_ROLLOUT_STEPS.value:
        raise emp_t.fail(
            "", f"n_rollouts x horizon must be <= {_limit(MAX_ROLLOUT_STEPS)} "
            f"({MAX_ROLLOUT_STEPS.protects}), got {steps}"
        )  # fmt: skip
    emp_t.done()
    original = _original(_Table(file, top.get("original", dict, default={}), "original."))

    cond_t = top.sub("conditions")
    conditions: dict[str, ConditionSpec] = {}
    for cname in list(cond_t.data):
        if not NAME_RE.fullmatch(cname):
            raise cond_t.fail(
                "", f"condition names must be {_NAME_RULE} (they name files), got {cname!r}"
            )
        conditions[cname] = _condition(cond_t.sub(cname), cname, base, check_files, places)
    if len(conditions) != 2:
        raise cond_t.fail("", f"'abba' needs exactly 2 conditions, got {len(conditions)}")
    if len(labels) != len(conditions):
        raise top.fail(
            "labels", f"needs one label per condition ({len(conditions)}), got {labels!r}"
        )

    survey_t = top.sub("survey")
    scale = survey_t.integer("scale", 2, MAX_SCALE)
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
    quality = _quality(_Table(file, top.get("quality", dict, default={}), "quality."))
    device = parse_device(top.sub("device")) if "device" in data else None
    recruitment = parse_recruitment(top.sub("recruitment")) if "recruitment" in data else None
    top.used.update(("device", "recruitment"))  # optional tables: named among the allowed keys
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
        allow_outside=allow_outside,
        text_paths=text_paths,
        max_break_s=max_break_s,
        max_session_s=max_session_s,
        min_free_mb=min_free_mb,
        quality=quality,
        title=title,
        counterbalance_comparison=counterbalance_comparison,
        original=original,
        device=device,
        recruitment=recruitment,
    )


def _original(t: _Table) -> OriginalModes:
    """[original]: the original code's switches, refused unless ``allow = true`` says so."""
    clean = OriginalModes()
    allow = t.get("allow", bool, default=False)
    rollouts = t.get("rollouts", str, default=clean.rollouts)
    history_reset = t.get("history_reset", bool, default=clean.history_reset)
    timeouts = t.get("timeouts", str, default=clean.timeouts)
    if t.get("pilot_queries_per_step", int, default=1) != 1:
        raise t.fail("pilot_queries_per_step", "a human's keys are read once per step (only 1)")
    try:
        modes = OriginalModes(rollouts=rollouts, timeouts=timeouts, history_reset=history_reset)
    except ValueError as e:
        raise t.fail("", str(e)) from None
    t.done()
    if not modes.is_clean and not allow:
        raise t.fail("", f"{modes.label()} is an original mode: set allow = true to study it")
    return modes


def _quality(t: _Table) -> QualityRules:
    d = QualityRules()
    rules = QualityRules(
        min_fps=t.number("min_fps", lo=0.0, default=d.min_fps),
        max_rtt_p95_ms=t.number("max_rtt_p95_ms", lo=0.0, default=d.max_rtt_p95_ms),
        max_aborted_episodes=t.integer("max_aborted_episodes", 0, default=d.max_aborted_episodes),
        max_excluded_pct=t.number("max_excluded_pct", 0.0, 100.0, default=d.max_excluded_pct),
    )
    t.done()
    return rules


_NAME_RULE = "1 to 32 letters, digits, _ or -"


def within(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies under it, symlinks and ``..`` resolved."""
    return path.resolve().is_relative_to(folder.resolve())


def allowed_folders(path: Path, base: Path) -> tuple[Path, ...]:
    """Where a protocol's texts and checkpoints may lie: the directory relative paths resolve
    against, the protocol's own folder and the study-server project. A filesystem root never
    counts (the default root of ``/x.toml`` would be ``/``)."""
    folders = [
        f for f in (base.resolve(), path.resolve().parent, PROJECT_ROOT) if f != Path(f.anchor)
    ]
    # A folder inside another adds nothing (protocols/ inside the repository root).
    return tuple(
        dict.fromkeys(f for f in folders if not any(f != g and within(f, g) for g in folders))
    )


def _place(t: _Table, key: str, base: Path, places: tuple[Path, ...] | None) -> Path:
    """The path of file key ``key``, refused when it lies outside ``places`` (None: anywhere)."""
    p = base / t.get(key, str)
    if places is not None and not any(within(p, f) for f in places):
        raise t.fail(
            key,
            f"{p} is outside {', '.join(map(str, places))}: move the file there or allow it "
            "explicitly (--allow-outside-paths)",
        )
    return p


def _check_size(t: _Table, key: str, p: Path, limit: Limit) -> None:
    size = p.stat().st_size
    if size > limit.value:
        raise t.fail(key, f"{p}: {size} bytes, more than {_limit(limit)} ({limit.protects})")


def _read_text(t: _Table, key: str, p: Path) -> str:
    _check_size(t, key, p, MAX_TEXT_BYTES)
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise t.fail(key, f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise t.fail(key, f"{p}: cannot read: {e.strerror or e}") from None


def _block(t: _Table, kind: Literal["practice", "condition"]) -> BlockSpec:
    block = BlockSpec(
        kind, t.integer("episodes", 1, MAX_EPISODES), t.integer("max_steps", 1, MAX_STEPS)
    )
    t.done()
    return block


def _condition(
    t: _Table, name: str, base: Path, check_files: bool, places: tuple[Path, ...] | None
) -> ConditionSpec:
    estimator = t.get("estimator", str)
    if estimator not in ESTIMATORS:
        raise t.fail("estimator", f"must be one of {ESTIMATORS}, got {estimator!r}")
    sha256 = t.get("checkpoint_sha256", str, default=None)
    if sha256 is not None and not SHA256_RE.fullmatch(sha256):
        raise t.fail("checkpoint_sha256", f"must be 64 lowercase hex digits, got {sha256!r}")
    if check_files:
        checkpoint = _place(t, "checkpoint", base, places)
        _check_checkpoint(t, checkpoint, sha256)
    else:  # nothing about the file is used: it is not looked at
        checkpoint = base / t.get("checkpoint", str)
    spec = ConditionSpec(
        name=name,
        c_emp=t.number("c_emp", 0.0, MAX_C_EMP),
        estimator=estimator,
        alpha=t.number("alpha", 0.0, 1.0),
        alpha_idle=t.number("alpha_idle", 0.0, 1.0),
        checkpoint=checkpoint,
        finetune_budget_s=t.number("finetune_budget_s", 0.0, MAX_FINETUNE_BUDGET_S),
        finetune=t.get("finetune", bool),
        checkpoint_sha256=sha256,
    )
    t.done()
    return spec


def _check_checkpoint(t: _Table, path: Path, sha256: str | None) -> None:
    """Load ``path`` as a session would: a copilot network of the right shape, finite weights,
    the manifest's and the protocol's sha256 (a bad file otherwise fails mid-study)."""
    if not path.is_file():
        raise t.fail("checkpoint", f"file not found: {path} (train the copilot first)")
    _check_size(t, "checkpoint", path, MAX_CHECKPOINT_BYTES)
    import torch  # here: only loads that check checkpoints pay for importing torch

    from study_server.copilot.checkpoint import load_qnet

    try:
        net, digest = load_qnet(path, shape=(COPILOT_OBS_DIM, N_ACTIONS))
    except ValueError as e:  # ours: format tag, shape, manifest hash
        why = str(e).removeprefix(f"{path}: ")
        raise t.fail("checkpoint", f"{path}: not a usable copilot checkpoint: {why}") from None
    except Exception as e:  # torch / pickle / zip: their text is long and says nothing useful
        raise t.fail(
            "checkpoint", f"{path}: not a saved Q-network ({type(e).__name__} reading it)"
        ) from None
    if not all(bool(torch.isfinite(p).all()) for p in net.parameters()):
        raise t.fail("checkpoint", f"{path}: the network has non-finite weights")
    if sha256 is not None and digest != sha256:
        raise t.fail("checkpoint", f"{path}: sha256 is {digest}, the protocol requires {sha256}")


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
