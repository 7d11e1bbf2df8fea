"""The validated protocol as frozen dataclasses (``load.load_protocol`` builds them)."""

from __future__ import annotations

import string
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from study_server.copilot.episode import ControlSpec
from study_server.lander.empowerment import EmpowermentConfig
from study_server.original_modes import OriginalModes
from study_server.server.device import DeviceRules
from study_server.server.recruitment import RecruitmentSpec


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


def about_copilot(text: str, label: str) -> str:
    """A per-copilot item as the participant reads it: it names its copilot (issue 27: the two
    copilots' items read the same). At the end, so that the protocol's wording (the paper's)
    still opens it: "I had sufficient control over the lander's movement. (copilot A)"."""
    return f"{text} (copilot {label})"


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
    max_session_s: float = 14400.0
    """The study's maximum time (from consent, wall time): a longer session ends as timed_out.
    No longer than the recruiting platform's maximum time allowed (Prolific's)."""
    estimated_session_s: float | None = None
    """The study's estimated time (what the platform is told); at most ``max_session_s``."""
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
        ``"<label>.<item id>"``, ``about=<label>`` and the copilot named in the item itself
        (``about_copilot``: the two copilots' items read differently); comparison items get
        their ``{condition}`` slots filled with labels, so the answer always means the same
        thing about the conditions whichever label a participant saw. Reversed, a comparison
        item's two slots are swapped ("copilot {noemp} to copilot {emp}"; same id,
        ``reversed=True``): its answer a on a scale of k then means what k + 1 - a means as
        written (``analysis.tables`` maps it).
        """
        items: list[SurveyItem] = []
        by_label = sorted(labels.items(), key=lambda kv: self.labels.index(kv[1]))
        for _, label in by_label:
            for it in self.survey_per_copilot:
                text = about_copilot(it.text, label)
                items.append(SurveyItem(f"{label}.{it.id}", text, it.scale, label, it.anchors))
        for it in self.survey_comparison:
            template = reverse_slots(it.text) if comparison_reversed else it.text
            text = template.format(**labels)
            items.append(
                SurveyItem(it.id, text, it.scale, None, it.anchors, reversed=comparison_reversed)
            )
        return tuple(items)
