"""The study protocol: a TOML file (`protocols/*.toml`) turned into frozen dataclasses.

Everything is validated on load (``load.load_protocol``; the package's modules: ``limits``,
``table``, ``model``, ``files``, ``checks``, ``load``), so that a protocol that loads is a
protocol that runs, failing before any participant does: types, ranges (numbers must be finite;
upper bounds are the ``Limit`` constants below, each saying what it protects), unknown and
missing keys, names (the study's name, condition names and labels are identifiers: they end up
in file names, the open link and shell commands), survey templates (only the ``{condition}``
slots, written bare, and each survey rendered once with the real labels), texts (non-empty, and
inline texts under the limit text files have), files (texts must be UTF-8; checkpoints load as
a ``COPILOT_OBS_DIM`` -> ``N_ACTIONS`` copilot network with the ``checkpoint_sha256`` the
protocol gives, if any). Every error names the file, the dotted key and the problem, e.g.
``protocols/x.toml: conditions.emp.alpha: must be in [0, 1], got 1.5``.

File layout (see ``protocols/ave_lunar_lander.toml`` for the full study)::

    name = "ave_lunar_lander"          # an identifier: the open link's ?study= value
    title = "Lunar Lander study"       # optional: the browser tab's title (default: name)
    seed = 2020                        # root of every per-participant seed
    labels = ["A", "B"]                # neutral copilot names, by block position
    counterbalance = "abba"            # AB / BA orders, balanced on finished + in progress
    pause_s = 1.5                      # minimum break between episodes (from the page showing it)
    max_break_s = 1200                 # optional: a longer break ends the session as abandoned
    max_session_s = 14400              # optional: the maximum time; a longer session times out
    estimated_session_s = 2700         # optional: the estimated time, at most max_session_s
    min_free_mb = 250                  # optional: serve refuses to start with less free space

    [texts]                            # Markdown; {max_break}, {max_session}, {practice_episodes},
                                       # {block_episodes} become this protocol's values (text_slots)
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

from study_server.server.protocol.checks import NAME_RE, NAME_RULE, SHA256_RE
from study_server.server.protocol.files import (
    PROJECT_ROOT,
    allowed_folders,
    default_root,
    within,
)
from study_server.server.protocol.limits import (
    LIMITS,
    MAX_C_EMP,
    MAX_CHECKPOINT_BYTES,
    MAX_EPISODES,
    MAX_FINETUNE_BUDGET_S,
    MAX_HORIZON,
    MAX_MIN_FREE_MB,
    MAX_N_ROLLOUTS,
    MAX_PAUSE_S,
    MAX_ROLLOUT_STEPS,
    MAX_SCALE,
    MAX_STEPS,
    MAX_TEXT_BYTES,
    MAX_VELOCITY_ITERATIONS,
    Limit,
    checks_help,
    limit_text,
)
from study_server.server.protocol.load import COUNTERBALANCE, TEXT_KEYS, load_protocol
from study_server.server.protocol.model import (
    BlockSpec,
    ConditionSpec,
    Protocol,
    QualityRules,
    SurveyItem,
    about_copilot,
    reverse_slots,
    slots,
)
from study_server.server.protocol.table import ProtocolError

_limit = limit_text  # the name tests and older callers use

__all__ = [
    "COUNTERBALANCE", "LIMITS", "MAX_CHECKPOINT_BYTES", "MAX_C_EMP", "MAX_EPISODES",
    "MAX_FINETUNE_BUDGET_S", "MAX_HORIZON", "MAX_MIN_FREE_MB", "MAX_N_ROLLOUTS", "MAX_PAUSE_S",
    "MAX_ROLLOUT_STEPS", "MAX_SCALE", "MAX_STEPS", "MAX_TEXT_BYTES", "MAX_VELOCITY_ITERATIONS",
    "NAME_RE", "NAME_RULE", "PROJECT_ROOT", "SHA256_RE", "TEXT_KEYS", "BlockSpec",
    "ConditionSpec", "Limit", "Protocol", "ProtocolError", "QualityRules", "SurveyItem",
    "about_copilot", "allowed_folders", "checks_help", "default_root", "limit_text",
    "load_protocol", "reverse_slots", "slots", "within",
]  # fmt: skip
