"""What ``study-server prolific`` does, computed from the participants' folders and the study's
submissions on the platform, before anything is sent (``make_plan``), and how it is printed.

A submission is matched to the participant whose first arrival carried its ID as SESSION_ID
(``recruitment.json``; the recruiting ID when that arrival had none). Then, by the submission's
status on the platform and the participant's here:

- ``RETURNED`` -> the participant is marked ``returned``; ``TIMED-OUT`` -> ``timed_out`` (unless
  they finished here: they may still submit late, so they are only listed);
- ``AWAITING REVIEW`` and finished here with a folder that verifies clean -> approved; finished
  but damaged, or not finished -> listed with why, nothing sent;
- screened out by the device check -> screened out on the platform as ``[recruitment]
  screen_out`` says: ``in_study`` completes the submission with the screened-out code (a
  workspace with in-study screening), ``return_request`` asks them to return it;
- approved (before or now) with a bonus due by ``[recruitment.bonus]`` -> one bulk bonus payment
  for all of them (set up, then paid), unless the audit file or the platform (the submission's
  ``bonus_payments``) says a bonus was paid or may have been: nobody is paid twice.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field

from study_server.platform.audit import Ledger
from study_server.platform.bonus import money
from study_server.server import recruitment_ids
from study_server.server.recruitment import RecruitmentSpec
from study_server.server.storage import ParticipantStore, read_jsonl

# Sent with a return request to a participant the device check screened out (free text; the
# platform builds its message around it).
SCREENED_OUT_REASON = "Your device did not meet the study's requirements (screened out)"
# The order steps are printed and made in: marks (local), approvals, then screen-outs and returns.
STEP_ORDER = {"mark": 0, "approve": 1, "screen_out": 2, "request_return": 2}


def norm(status: object) -> str:
    """The platform's status spelled one way: ``awaiting_review`` -> ``AWAITING REVIEW``,
    ``TIMED-OUT`` -> ``TIMED OUT``."""
    return " ".join(str(status).upper().replace("_", " ").replace("-", " ").split())


@dataclass(frozen=True)
class Step:
    """One thing the run does to one participant: a local mark or a platform call."""

    what: str  # "mark", "approve", "screen_out", "request_return"
    participant: str
    submission: str
    why: str
    arg: str = ""  # mark: the status; screen_out: the code; request_return: the reason


@dataclass
class Plan:
    study: str
    submissions: int
    steps: list[Step] = field(default_factory=list)
    bonuses: list[dict] = field(default_factory=list)
    """One row per bonus to pay: participant, submission, cents and the rule's inputs."""
    listed: list[tuple[str, str, str]] = field(default_factory=list)
    """(participant, submission, why) of everyone nothing is sent for, and why."""

    def calls(self) -> list[tuple[str, str, dict | None, str]]:
        """Every platform call, in order, as (method, path, body, why); marks are not calls."""
        out = []
        for s in self.steps:
            path = f"/api/v1/submissions/{s.submission}/"
            if s.what == "approve":
                out.append(("POST", path + "transition/", {"action": "APPROVE"}, s))
            elif s.what == "screen_out":
                body = {"action": "COMPLETE", "completion_code": s.arg}
                out.append(("POST", path + "transition/", body, s))
            elif s.what == "request_return":
                body = {"request_return_reasons": [s.arg]}
                out.append(("POST", path + "request-return/", body, s))
        return [(m, p, b, f"{s.participant}: {s.why}") for m, p, b, s in out]

    def csv_bonuses(self) -> str:
        return "".join(f"{r['submission']},{money(r['cents'])}\n" for r in self.bonuses)

    def format(self, applying: bool) -> str:
        head = "APPLYING" if applying else "DRY RUN: nothing is sent or written (--apply does it)"
        lines = [f"Prolific study {self.study}: {self.submissions} submissions. {head}"]
        marks = [s for s in self.steps if s.what == "mark"]
        for s in marks:
            lines.append(f"  mark {s.participant} {s.arg} (platform.json): {s.why}")
        for method, path, body, why in self.calls():
            lines.append(f"  {method} {path} {json.dumps(body)}  # {why}")
        if self.bonuses:
            body = {"study_id": self.study, "csv_bonuses": self.csv_bonuses()}
            who = "; ".join(
                f"{r['participant']} {money(r['cents'])} ({r['landings']} landings x "
                f"{money(r['per_landing_cents'])}, max {money(r['max_cents'])})"
                for r in self.bonuses
            )
            lines.append(f"  POST /api/v1/submissions/bonus-payments/ {json.dumps(body)}  # {who}")
            pay = "/api/v1/bulk-bonus-payments/<id the set-up answers>/pay/"
            lines.append(f"  POST {pay}  # pays them")
        if not (self.steps or self.bonuses):
            lines.append("  nothing to do")
        if self.listed:
            lines.append("Nothing sent for:")
            lines.extend(f"  {p or '-'} {sid or '-'}: {why}" for p, sid, why in self.listed)
        return "\n".join(lines)


def participants_of(root, study_name: str) -> dict[str, tuple[str, str]]:
    """Submission ID (else recruiting ID) -> (participant, recruiting ID), open link arrivals."""
    out: dict[str, tuple[str, str]] = {}
    for rid, entry in recruitment_ids.read_ids(root).get(study_name, {}).items():
        params = entry.get("params") if isinstance(entry.get("params"), dict) else {}
        out[str(params.get("SESSION_ID") or rid)] = (entry["participant"], rid)
    return out


def study_ids(root, study_name: str) -> set[str]:
    """The STUDY_IDs the study's arrivals carried."""
    ids = set()
    for entry in recruitment_ids.read_ids(root).get(study_name, {}).values():
        params = entry.get("params") if isinstance(entry.get("params"), dict) else {}
        if params.get("STUDY_ID"):
            ids.add(str(params["STUDY_ID"]))
    return ids


def make_plan(
    store: ParticipantStore,
    spec: RecruitmentSpec,
    study_name: str,
    study: str,
    submissions: list[dict],
    ledger: Ledger,
    verify: Callable[[str], list[str]],
    bonus_payments: Callable[[str], list],
) -> Plan:
    """The plan for ``submissions`` (the platform's list for ``study``); ``verify(pid)``: the
    folder's problems; ``bonus_payments(sid)``: what the platform says it paid that submission."""
    plan = Plan(study, len(submissions))
    known = participants_of(store.root, study_name)
    seen: set[str] = set()
    approved: list[tuple[str, str]] = []
    for sub in submissions:
        sid, status = str(sub.get("id", "")), norm(sub.get("status", ""))
        match = known.get(sid) or known.get(str(sub.get("participant_id", "")))
        if match is None:
            plan.listed.append(("", sid, f"{status}; nobody arrived here with this submission"))
            continue
        pid = match[0]
        seen.add(pid)
        try:
            here = store.status(pid)
        except OSError as e:
            plan.listed.append((pid, sid, f"{status}; folder unreadable ({e})"))
            continue
        _one(plan, spec, ledger, verify, pid, sid, status, here, sub, approved)
    for pid, _ in known.values():
        if pid not in seen:
            plan.listed.append((pid, "", "no submission on the platform carries their session"))
    plan.steps.sort(key=lambda s: STEP_ORDER[s.what])  # stable: submissions' order within
    if spec.bonus is not None:
        for pid, sid in approved:
            _bonus(plan, spec, store, ledger, bonus_payments, pid, sid)
    return plan


def _one(plan, spec, ledger, verify, pid, sid, status, here, sub, approved) -> None:
    def step(what: str, why: str, arg: str = "") -> None:
        plan.steps.append(Step(what, pid, sid, why, arg))

    def listed(why: str) -> None:
        plan.listed.append((pid, sid, f"{status}; {why}"))

    if status == "RETURNED":
        if here not in ("returned", "withdrawn"):
            step("mark", "returned on the platform", "returned")
        return
    if status == "TIMED OUT":
        if here == "done":
            listed("finished here, timed out on the platform: they may still submit; nothing done")
        elif here not in ("timed_out", "withdrawn"):
            step("mark", "timed out on the platform (its maximum time)", "timed_out")
        return
    if status == "APPROVED":
        approved.append((pid, sid))
        return
    if here == "screened_out" and status in ("AWAITING REVIEW", "ACTIVE"):
        if sid in ledger.screened_out or sid in ledger.returns_requested:
            listed("screened out: the call was made by an earlier run")
        elif spec.screen_out == "in_study":
            step("screen_out", "screened out by the device check", spec.code("screened_out"))
        elif status != "AWAITING REVIEW":
            listed("screened out: a return can be requested once they submit")
        elif sub.get("return_requested"):
            listed("screened out: a return was requested already")
        else:
            step("request_return", "screened out by the device check", SCREENED_OUT_REASON)
        return
    if status != "AWAITING REVIEW":
        listed(f"status here {here}: nothing to do yet")
        return
    if sid in ledger.approved:  # the platform's list can lag its own answer
        listed("approved by an earlier run (its answer is in the audit file)")
        approved.append((pid, sid))
        return
    if here != "done":
        if here == "withdrawn":
            listed("withdrawn here: decide by hand (approve, or ask them to return)")
        else:
            listed(f"not finished here (status {here}): not approved")
        return
    problems = verify(pid)
    if problems:
        more = f" (+{len(problems) - 1} more: study-server verify)" if len(problems) > 1 else ""
        listed(f"finished, but the folder does not verify: {problems[0]}{more}")
        return
    step("approve", "finished; folder verifies clean")
    approved.append((pid, sid))


def _bonus(plan, spec, store, ledger, bonus_payments, pid, sid) -> None:
    events, _ = read_jsonl(store.dir(pid) / "events.jsonl")
    due = spec.bonus.due(events)
    if due["cents"] <= 0:
        why = f"no bonus due ({due['landings']} landings in {due['episodes']} episodes)"
        plan.listed.append((pid, sid, why))
        return
    if sid in ledger.paid:
        plan.listed.append((pid, sid, "approved; its bonus was paid by an earlier run"))
        return
    if sid in ledger.pay_unknown:
        why = ledger.pay_unknown[sid]
        plan.listed.append((pid, sid, f"approved; bonus may have been paid ({why}): never paid "
                            "again by this command, check on the platform"))  # fmt: skip
        return
    paid = bonus_payments(sid)
    if paid:
        plan.listed.append((pid, sid, f"approved; the platform shows bonuses {paid} (cents) paid "
                            "already: not paid again"))  # fmt: skip
        return
    plan.bonuses.append({"participant": pid, "submission": sid, **due})
