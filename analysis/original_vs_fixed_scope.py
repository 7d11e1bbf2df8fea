"""What analysis/original_vs_fixed.py's page varied and what it did not: the sentence that says
which of the original code's switches were on in a copilot training there, and the list of every
difference from the original that no arm on the page varies (issue 29: claims no stronger than
the numbers). Both are made from the page's own arms, so a new arm changes them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields

from study_server.original_modes import OriginalModes

# Each switch of OriginalModes as the page names it, and what it is when never on.
SWITCHES = {
    "rollouts": "the in-place rollouts (`rollouts`)",
    "pilot_queries_per_step": "the pilot's double query (`pilot_queries_per_step = 2`)",
    "timeouts": (
        "terminal timeouts in training (`timeouts = terminal`): on a pilot alone they change "
        "nothing (the same episodes, [original-alone.md](original-alone.md)), so they act only "
        "through learning, which no arm here measured"
    ),
    "history_reset": (
        "the histories kept across episodes (`history_reset = false`): the copilot's in "
        "training, and Laggy's memory, which alone moves the Laggy pilot from 17.5 to 21.0 % "
        "([original-alone.md](original-alone.md))"
    ),
    "full_pilot_epsilon": (
        "the full pilot acting epsilon-greedy 0.02 (`full_pilot_epsilon`): measured on pilots "
        "alone only ([original-alone.md](original-alone.md))"
    ),
    "selection": (
        "the original's checkpoint rule (`selection = mean_step_reward`: every 10,000 env steps, "
        "the best rounded mean of the last 100 per-step rewards); the arms here keep the best of "
        "frozen evaluations on the clean game every 50 episodes{gain}"
    ),
    "history_source": (
        "the training history of the env's own, separately drawn pilot queries "
        "(`history_source = env_query`)"
    ),
    "budget": "500,000 env steps of training (`budget = env_steps`; the arms here: 500 episodes)",
}
assert set(SWITCHES) == {f.name for f in fields(OriginalModes)}, "name every switch"

# Differences from the original that are not switches: no arm varies them.
NOT_SWITCHES = (
    "The paper's selection. Table 2's numbers are, by its text, the best copilot over the "
    "training pilots (the original trained with noop, laggy, noisy and sensor) and, for emp "
    "only, over a c_emp sweep, averaged across 10 seeds (`docs/paper.md`, item 10). Every "
    "column here is one copilot per seed, trained with the evaluation pilot at c_emp 0.001. "
    "`simulate --metric paper` is one reading of that selection, not the paper's, and no run "
    "here uses it.",
    "One full pilot per run. The original trained a full pilot in every run, so a seed's emp and "
    "no-emp columns flew different pilots (`docs/paper.md`, item 8); no arm here does that.",
    "Ten seeds: here 6 (Noisy) and 4 (Laggy).",
    "The original's randomness: nothing in it was seeded in effect (its env, pad chunk and pilots "
    "drew from global generators reseeded from the OS), so its runs cannot be replayed; every "
    "episode here is seeded.",
    "The framework: TensorFlow 1 and baselines' deepq against this project's torch learner, with "
    "the same hyperparameters but not checked to share initialisation or numerics, and a "
    "learning start of 1,000 transitions in the buffer against the original's first update at "
    "step 1,001.",
    "The original as it ran: its committed code cannot run as it stands (`docs/paper.md`, "
    '"The committed code as it stands"), so every behaviour switched here is the code\'s '
    "reading, not an observation of a run.",
)


def _never_on(modes: Sequence[OriginalModes]) -> list[str]:
    """The switches that no one of ``modes`` turns on, in OriginalModes' order."""
    on = {k for m in modes for k in m.changed()}
    return [f.name for f in fields(OriginalModes) if f.name not in on]


def varied(by_pilot: Mapping[str, Sequence[OriginalModes]]) -> str:
    """The intro's sentence: per pilot, the switches on in some copilot training here."""
    parts = []
    for pilot, modes in by_pilot.items():
        on = sorted({k for m in modes for k in m.changed()},
                    key=[f.name for f in fields(OriginalModes)].index)  # fmt: skip
        together = [m for m in modes if len(m.changed()) > 1]
        names = ", ".join(f"`{k}`" for k in on) or "none"
        extra = f" ({len(together)} arm(s) with several at once)" if together else ", one at a time"
        parts.append(f"{pilot.capitalize()}: {names}{extra}")
    return (
        "Switches on in a copilot training on this page, each arm's copilots paired on seed with "
        "the clean ones: " + "; ".join(parts) + ". Every other switch is off in every arm."
    )


def selection_gain(manifests: Mapping[str, Sequence[dict]]) -> str:
    """What the evaluation selection picks over the average checkpoint, from the manifests of
    each pilot's copilots that it selected (by pilot)."""
    parts = []
    for pilot, ms in manifests.items():
        picked, mean = [], []
        for m in ms:
            sel = m.get("selection", {})
            evals = [e["success"] for e in sel.get("evaluations", [])]
            if evals and sel.get("selected_success") is not None:
                picked.append(100 * sel["selected_success"])
                mean.append(100 * sum(evals) / len(evals))
        if picked:
            a, b = sum(picked) / len(picked), sum(mean) / len(mean)
            parts.append(
                f"{pilot.capitalize()} {a:.1f} % against {b:.1f} % ({len(picked)} copilots)"
            )
    if not parts:
        return ""
    return (
        ": the kept checkpoint's own selection evaluation against the mean of all of a "
        "training's selection evaluations, " + "; ".join(parts) + " (the kept one is a "
        "maximum, so part of its lead is the evaluations' noise)"
    )


def not_tested(
    by_pilot: Mapping[str, Sequence[OriginalModes]],
    manifests: Mapping[str, Sequence[dict]],
    full_pilots: Sequence[str],
) -> str:
    """The page's "What this does not test" section (``manifests``: each pilot's copilots
    selected by evaluation, for what that selection picks; ``full_pilots``: the runs' full
    pilot paths, ``{seed}`` where each seed had its own)."""
    gain = selection_gain(manifests)
    lines = ["## What this does not test", "",
             "Switches of `OriginalModes` on in no copilot training here:", ""]  # fmt: skip
    never = {pilot: _never_on(modes) for pilot, modes in by_pilot.items()}
    common = [k for k in SWITCHES if all(k in n for n in never.values())]
    lines += [f"- {SWITCHES[k].format(gain=gain)}." for k in common] or ["- none."]
    for pilot, names in never.items():
        own = [k for k in names if k not in common]
        if own:
            lines.append(
                f"- {pilot.capitalize()} only: " + "; ".join(SWITCHES[k] for k in own) + "."
            )
    lines += ["", "Differences from the original that are not switches:", ""]
    lines += [f"- {text}" for text in NOT_SWITCHES]
    if not any("{seed}" in path for path in full_pilots):
        lines.append(
            "- The original's own full pilots (lr 1e-3, 500,000 steps, baselines' checkpoint "
            "rule; six of them, one per seed, in "
            "[original-full-pilots.md](original-full-pilots.md)): every arm here flies "
            + ", ".join(sorted({f"`{p}`" for p in full_pilots}))
            + "."
        )
    return "\n".join(lines) + "\n"
