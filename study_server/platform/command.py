"""``study-server prolific``: the study's submissions on Prolific, synced with its participants.

Dry run by default: it reads the study's submissions (read-only calls) and prints every call an
``--apply`` run would make, and why; nothing is sent or written. ``--apply`` makes them, in the
printed order (marks, approvals, screen-outs and return requests, then one bulk bonus payment),
each written to the audit file before it is sent and its answer after (``audit.py``); the
first call the platform refuses stops the run (one line), and the same command run again goes on
where it stopped without repeating anything done (``audit.Ledger``, the submissions' statuses and
their ``bonus_payments``). Two ``--apply`` runs never overlap (the audit file is locked).
"""

from __future__ import annotations

import fcntl
import sys
from dataclasses import dataclass
from pathlib import Path

from study_server.paths import DATA, STUDY_PROTOCOL
from study_server.platform.audit import AUDIT_FILE, AuditFile, Ledger
from study_server.platform.marks import write_mark
from study_server.platform.plan import Plan, make_plan, study_ids
from study_server.platform.prolific import DEFAULT_API, ApiError, ProlificClient, check_api_url
from study_server.platform.token import TOKEN_ENV, TokenProblem, read_token
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.recruitment_ids import RecruitmentFileUnreadable
from study_server.server.storage import ParticipantStore
from study_server.writes import WriteFailed


@dataclass
class ProlificConfig:
    """Sync the study's Prolific submissions with its participants: approve those who finished
    with a folder that verifies clean, list the others with why, mark returned and timed-out
    submissions on the participant, screen out as [recruitment] screen_out says, and pay the
    bonuses [recruitment.bonus] gives. Prints the plan (a dry run) unless --apply. The API token
    comes from $PROLIFIC_API_TOKEN or --token-file (a file only you can read), never the
    command line."""

    protocol: Path = STUDY_PROTOCOL
    """The protocol served (its [recruitment] table must name platform "prolific")."""
    data: Path = DATA
    """Folder holding all participants' data (and recruitment.json)."""
    apply: bool = False
    """Make the calls (default: print them only)."""
    study_id: str = ""
    """The Prolific study ID (default: the STUDY_ID the participants arrived with)."""
    api_url: str = DEFAULT_API
    """The API's address (https; http only on loopback, e.g. a rehearsal's local stand-in)."""
    token_file: Path | None = None
    """A file holding the API token, readable by you alone (chmod 600).
    Default: $PROLIFIC_API_TOKEN."""
    audit: Path | None = None
    """The append-only audit file (default: <data>/platform_audit.jsonl)."""

    def run(self) -> None:
        try:
            code = self._run()
        except (ProtocolError, TokenProblem, RecruitmentFileUnreadable, ValueError) as e:
            raise SystemExit(f"error: {e}") from None
        if code:
            raise SystemExit(code)

    def _run(self) -> int:
        protocol = load_protocol(self.protocol, check_files=False, allow_outside=True)
        spec = protocol.recruitment
        if spec is None or spec.platform != "prolific":
            raise ValueError(f'{self.protocol}: [recruitment] platform must be "prolific"')
        store = ParticipantStore(self.data)
        study = self.study_id or _one_study(store, protocol.name)
        api = check_api_url(self.api_url)
        token = read_token(self.token_file)
        audit_path = self.audit or self.data / AUDIT_FILE
        audit = None
        if self.apply:
            audit = AuditFile(audit_path)
            try:  # two runs at once could each pay the same bonus
                fcntl.flock(audit._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ValueError(f"{audit_path}: another --apply run is using it") from None
        client = ProlificClient(api, token, audit)
        try:
            if audit is not None:
                audit.start(study=study, protocol=protocol.name, api=api)
            plan = self._plan(client, store, spec, protocol.name, study, audit_path)
            print(plan.format(applying=self.apply))
            if audit is None:
                return 0
            return _apply(plan, client, store, audit)
        except ApiError as e:
            print(f"error: {e}", file=sys.stderr)
            if audit is not None:
                audit.end(f"stopped: {e}")
                print(
                    f"stopped; every call so far is in {audit_path}. Run the same command again "
                    "to go on (nothing done is repeated).",
                    file=sys.stderr,
                )
            return 1
        finally:
            if audit is not None:
                audit.close()

    def _plan(self, client, store, spec, name, study, audit_path) -> Plan:
        from study_server.experimenter.verify import verify_participant  # reads rerun: load it late

        submissions = client.submissions(study)

        def verify(pid: str) -> list[str]:
            return [str(p) for p in verify_participant(store, store.dir(pid))]

        def paid(sid: str) -> list:
            return client.submission(sid).get("bonus_payments") or []

        ledger = Ledger.read(audit_path)
        return make_plan(store, spec, name, study, submissions, ledger, verify, paid)


def _one_study(store: ParticipantStore, name: str) -> str:
    ids = study_ids(store.root, name)
    if len(ids) != 1:
        found = f"several ({', '.join(sorted(ids))})" if ids else "none"
        raise ValueError(
            f"the study's arrivals carried {found} STUDY_ID: give --study-id (the Prolific study)"
        )
    return ids.pop()


def _apply(plan: Plan, client: ProlificClient, store: ParticipantStore, audit: AuditFile) -> int:
    """Make the plan's calls in order; the first refusal raises ApiError (the caller stops)."""
    done = 0
    for s in plan.steps:
        if s.what == "mark":
            try:
                write_mark(store.dir(s.participant), s.arg)
            except WriteFailed as e:
                raise ApiError(f"{s.participant}: mark {s.arg} not written ({e})") from None
            audit.mark(s.participant, s.submission, s.arg)
        elif s.what == "approve":
            client.approve(s.submission, s.participant)
        elif s.what == "screen_out":
            client.screen_out(s.submission, s.arg, s.participant)
        elif s.what == "request_return":
            client.request_return(s.submission, [s.arg], s.participant)
        done += 1
    if plan.bonuses:
        rows = plan.bonuses
        bulk = client.set_up_bonuses(plan.study, plan.csv_bonuses(), rows)
        bulk_id = str((bulk or {}).get("id", ""))
        if not bulk_id:
            raise ApiError(f"the bonus set-up answered no id: {bulk!r}")
        client.pay_bonuses(bulk_id, rows)
        done += 2
    audit.end("complete")
    waited = f"; waited {client.waited_s:.0f} s for the rate limit" if client.waited_s else ""
    print(f"applied: {done} steps, {len(plan.bonuses)} bonuses paid{waited}")
    return 0


__all__ = ["ProlificConfig", "TOKEN_ENV"]
