"""``load_protocol``: a protocol file read, every check run (``checks``, ``files``, the
``Limit`` bounds), and the validated ``Protocol`` built; any problem is one ``ProtocolError``
line naming the file, the dotted key and the problem."""

from __future__ import annotations

import hashlib
import tomllib
from pathlib import Path
from typing import Literal

from study_server.lander.empowerment import ESTIMATORS, EmpowermentConfig
from study_server.original_modes import OriginalModes
from study_server.server.device import parse_device
from study_server.server.protocol.checks import (
    NAME_RE,
    NAME_RULE,
    SHA256_RE,
    check_name,
    check_not_empty,
    check_size,
    template_slots,
)
from study_server.server.protocol.files import (
    allowed_folders,
    check_checkpoint,
    default_root,
    place,
    read_text,
)
from study_server.server.protocol.limits import (
    MAX_C_EMP,
    MAX_EPISODES,
    MAX_FINETUNE_BUDGET_S,
    MAX_HORIZON,
    MAX_MIN_FREE_MB,
    MAX_N_ROLLOUTS,
    MAX_PAUSE_S,
    MAX_ROLLOUT_STEPS,
    MAX_SCALE,
    MAX_STEPS,
    MAX_VELOCITY_ITERATIONS,
    fmt,
    limit_text,
)
from study_server.server.protocol.model import (
    BlockSpec,
    ConditionSpec,
    Protocol,
    QualityRules,
    SurveyItem,
    slots,
)
from study_server.server.protocol.table import ProtocolError, Table
from study_server.server.protocol.text_slots import render_text
from study_server.server.recruitment import parse_recruitment

COUNTERBALANCE = ("abba",)
TEXT_KEYS = ("consent", "instructions", "debrief")


def load_protocol(
    path: str | Path,
    *,
    check_files: bool = True,
    root: str | Path | None = None,
    allow_outside: bool = False,
    require_texts: bool | None = None,
) -> Protocol:
    """Read and validate a protocol file.

    ``check_files=False`` skips every check of checkpoints (existence, format, shape, sha256;
    texts must still load when they exist; missing texts become empty strings) so that parsing
    can be tested without trained copilots; ``require_texts=True`` still requires every text
    (``participant new --allow-missing-checkpoints``: participants read them; default: as
    ``check_files``). A text that exists must never be empty. ``root`` overrides the directory
    relative paths resolve against. ``allow_outside`` lets texts and checkpoints lie outside the
    allowed folders (package docstring).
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

    top = Table(file, data)
    name = check_name(top, "name", top.get("name", str), "it is the open link's ?study= value")
    title = check_size(top, "title", top.get("title", str, default="")).strip()
    seed = top.integer("seed", lo=0)
    pause_s = top.number("pause_s", 0.0, MAX_PAUSE_S)
    max_break_s = top.number("max_break_s", lo=1.0, default=Protocol.max_break_s)
    if max_break_s <= pause_s:
        raise top.fail("max_break_s", f"must be longer than pause_s ({fmt(pause_s)})")
    max_session_s = top.number("max_session_s", lo=1.0, default=Protocol.max_session_s)
    estimated_session_s = None
    if top.get("estimated_session_s", float, default=None) is not None:
        estimated_session_s = top.number("estimated_session_s", lo=1.0, hi=max_session_s)
    min_free_mb = top.number("min_free_mb", 0.0, MAX_MIN_FREE_MB, default=Protocol.min_free_mb)
    counterbalance = top.get("counterbalance", str)
    if counterbalance not in COUNTERBALANCE:
        raise top.fail("counterbalance", f"must be one of {COUNTERBALANCE}, got {counterbalance!r}")

    labels_raw = top.get("labels", list)
    for i, lab in enumerate(labels_raw):
        if not isinstance(lab, str) or not NAME_RE.fullmatch(lab):
            raise top.fail("labels", f"item {i} must be {NAME_RULE}, got {lab!r}")
    if len(set(labels_raw)) != len(labels_raw):
        raise top.fail("labels", f"must be unique, got {labels_raw!r}")
    labels = tuple(labels_raw)

    texts_t = top.sub("texts")
    texts: dict[str, str] = {}
    text_paths: dict[str, Path] = {}
    required = check_files if require_texts is None else require_texts
    for key in TEXT_KEYS:
        p = place(texts_t, key, base, places)
        if p.is_file():
            texts[key] = check_not_empty(texts_t, key, read_text(texts_t, key, p), str(p))
            text_paths[key] = p
        elif required:
            raise texts_t.fail(key, f"file not found: {p}")
        else:
            texts[key] = ""
    texts_t.done()

    practice = _block(top.sub("practice"), "practice")
    condition_block = _block(top.sub("condition_block"), "condition")
    values = {
        "max_break_s": max_break_s, "max_session_s": max_session_s,
        "practice_episodes": practice.episodes, "block_episodes": condition_block.episodes,
    }  # fmt: skip
    texts = {k: render_text(texts_t, k, v, values) for k, v in texts.items()}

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
            "", f"n_rollouts x horizon must be <= {limit_text(MAX_ROLLOUT_STEPS)} "
            f"({MAX_ROLLOUT_STEPS.protects}), got {steps}"
        )  # fmt: skip
    emp_t.done()
    original = _original(Table(file, top.get("original", dict, default={}), "original."))

    cond_t = top.sub("conditions")
    conditions: dict[str, ConditionSpec] = {}
    for cname in list(cond_t.data):
        if not NAME_RE.fullmatch(cname):
            raise cond_t.fail(
                "", f"condition names must be {NAME_RULE} (they name files), got {cname!r}"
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
    anchors = tuple(check_size(survey_t, "anchors", a) for a in anchors_raw)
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
    quality = _quality(Table(file, top.get("quality", dict, default={}), "quality."))
    device = parse_device(top.sub("device")) if "device" in data else None
    recruitment = parse_recruitment(top.sub("recruitment")) if "recruitment" in data else None
    top.used.update(("device", "recruitment"))  # optional tables: named among the allowed keys
    top.done()

    protocol = Protocol(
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
        estimated_session_s=estimated_session_s,
        min_free_mb=min_free_mb,
        quality=quality,
        title=title,
        counterbalance_comparison=counterbalance_comparison,
        original=original,
        device=device,
        recruitment=recruitment,
    )
    _render_survey(protocol, survey_t)
    return protocol


def _render_survey(protocol: Protocol, survey_t: Table) -> None:
    """Every survey a participant can be shown (each order's labels, both directions), rendered
    once now with the real labels, so that a template that would fail or bloat on a page fails
    here instead."""
    for order in protocol.orders():
        labels = {c: protocol.labels[i] for i, c in enumerate(order)}
        for reversed_ in (False, True) if protocol.counterbalance_comparison else (False,):
            try:
                protocol.survey_items(labels, reversed_)
            except (ValueError, KeyError, IndexError) as e:  # the checks above should prevent it
                raise survey_t.fail("", f"cannot be rendered with labels {labels}: {e!r}") from None


def _original(t: Table) -> OriginalModes:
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


def _quality(t: Table) -> QualityRules:
    d = QualityRules()
    rules = QualityRules(
        min_fps=t.number("min_fps", lo=0.0, default=d.min_fps),
        max_rtt_p95_ms=t.number("max_rtt_p95_ms", lo=0.0, default=d.max_rtt_p95_ms),
        max_aborted_episodes=t.integer("max_aborted_episodes", 0, default=d.max_aborted_episodes),
        max_excluded_pct=t.number("max_excluded_pct", 0.0, 100.0, default=d.max_excluded_pct),
    )
    t.done()
    return rules


def _block(t: Table, kind: Literal["practice", "condition"]) -> BlockSpec:
    block = BlockSpec(
        kind, t.integer("episodes", 1, MAX_EPISODES), t.integer("max_steps", 1, MAX_STEPS)
    )
    t.done()
    return block


def _condition(
    t: Table, name: str, base: Path, check_files: bool, places: tuple[Path, ...] | None
) -> ConditionSpec:
    estimator = t.get("estimator", str)
    if estimator not in ESTIMATORS:
        raise t.fail("estimator", f"must be one of {ESTIMATORS}, got {estimator!r}")
    sha256 = t.get("checkpoint_sha256", str, default=None)
    if sha256 is not None and not SHA256_RE.fullmatch(sha256):
        raise t.fail("checkpoint_sha256", f"must be 64 lowercase hex digits, got {sha256!r}")
    if check_files:
        checkpoint = place(t, "checkpoint", base, places)
        check_checkpoint(t, checkpoint, sha256)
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


def _items(
    survey_t: Table,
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
        t = Table(survey_t.file, entry, f"{survey_t.key(key)}[{i}].")
        item_id = t.get("id", str)
        if not item_id or not all(c.isalnum() or c in "_-" for c in item_id):
            raise t.fail("id", f"must be a non-empty word (letters, digits, _ -), got {item_id!r}")
        text = check_size(t, "text", t.get("text", str))
        template_slots(t, "text", text, () if key == "per_copilot" else tuple(conditions))
        t.done()
        items.append(SurveyItem(item_id, text, scale, None, anchors))
    if not items:
        raise survey_t.fail(key, "needs at least one item")
    return tuple(items)
