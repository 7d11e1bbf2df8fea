"""``OpenLink``: a participant created, or found again, from the study's open link.

A recruiting platform sends everyone to one address, ``/?study=<protocol name>&PROLIFIC_PID=...``
(the protocol's ``[recruitment]`` table says which parameters). The first arrival of a recruiting
ID creates a participant exactly as ``participant new`` does (``ParticipantStore.create``: the
same balanced order) and maps the ID to it in ``recruitment.json``; every later arrival of that
ID gets that participant back. Look-up, creation and mapping happen under the data folder's lock,
so two tabs (or two servers) opening the link at once still make one participant.

Nobody takes over someone else's session: knowing a recruiting ID is not enough to resume its
participant through the open link. A later arrival must carry what only that participant has:
the platform's session parameter of the first arrival (``SESSION_PARAMS``: Prolific's SESSION_ID,
new for each person's submission), or the secret cookie (``COOKIE``) set
in the first arrival's browser (only its sha256 is kept, in ``recruitment.json``). Anyone else
gets the page saying the session is open elsewhere (``elsewhere``), logged once per participant
and never with the ID. Their own ``?p=<token>`` link keeps working as ever.

Creation is limited so that a scripted flood can fill neither the disk nor the counterbalancing,
and one source cannot starve the rest: at most ``per_minute`` new participants in any minute,
``per_address`` in any hour from one client address, and ``max_participants`` in all from the
open link of this study, counted in the data folder for every process serving it
(``open_link_limits``); each refusal is one line in the server's log (never the ID).

``recruitment.json`` missing while participants came through the open link (their ``created``
events say so: ``recruitment_ids.RecruitmentFileMissing``) stops the open link: every arrival
gets the "unavailable" page, and the log says why once (again once it is restored and lost
again), since a returning ID would otherwise get a second participant.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from study_server.log_budget import LogBudget
from study_server.server import open_link_limits, recruitment_ids
from study_server.server.open_link_limits import CreationLimits
from study_server.server.protocol import Protocol
from study_server.server.recruitment import STUDY_PARAM, VALUE_RE
from study_server.server.recruitment_ids import RECRUITMENT_IDS as RECRUITMENT
from study_server.server.storage import ParticipantRecord, ParticipantStore, RecordUnreadable

log = logging.getLogger(__name__)

# What an arrival came to: a participant ("created", "resumed"), or why not.
KINDS = ("created", "resumed", "closed", "bad_id", "busy", "full", "unavailable", "elsewhere")
COOKIE = "ave_open"  # the cookie set at a first arrival (web/recruit.remember_arrival)
# The platform's parameter that is new for each person's take of the study (per platform).
SESSION_PARAMS = {"prolific": "SESSION_ID"}


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Arrival:
    kind: str  # one of KINDS
    record: ParticipantRecord | None = None
    token: str = ""  # "created": the new participant's secret token (their own link)
    id_param: str = ""  # the URL parameter that should carry the recruiting ID
    cookie: str = ""  # "created": the secret cookie for this browser (``COOKIE``)


class OpenLink:
    """The open link of ``protocol`` (its ``[recruitment]`` table) over ``store``; thread-safe."""

    def __init__(
        self,
        store: ParticipantStore,
        protocol: Protocol,
        *,
        per_minute: int = 20,
        max_participants: int = 1000,
        per_address: int = 5,
        clock: Callable[[], float] = time.time,  # wall clock: shared by the study's processes
    ):
        self.store = store
        self.protocol = protocol
        self.limits = CreationLimits(per_minute, per_address, max_participants)
        self._clock = clock
        self._lock = threading.Lock()
        self._stopped = False  # recruitment.json found missing (logged once)
        # Refusals a source can repeat at will (fake IDs, broken links): at most a few lines per
        # kind a minute, the rest summarised, as the gate's lines are.
        self._lines = LogBudget(log)
        self._refused: set[str] = set()  # participants whose refused resumption was logged

    @property
    def open(self) -> bool:
        return self.protocol.recruitment is not None

    def arrive(
        self, query: dict[str, str | None], cookie: str = "", address: str | None = None
    ) -> Arrival:
        """The participant for the page's URL parameters ``query`` (``page_reports.parse_query``:
        length-capped; None for a value over-long or given twice); ``cookie``: the page's
        ``COOKIE``, if it has one; ``address``: the client's (behind a trusted proxy, the one it
        forwarded for), which a new participant counts against; None: not limited by address."""
        who = address or "this machine"  # whom the log's budget counts the lines of
        spec = self.protocol.recruitment
        if spec is None or query.get(STUDY_PARAM, "") not in (self.protocol.name, None):
            self._lines.note(
                "closed", who, "open link: no open link for the study named in this address"
            )
            return Arrival("closed")
        # Every parameter of the open link's own whole and once, or the link is incomplete: a
        # payment parameter dropped, or one of two IDs taken, would be silently wrong.
        problem = link_problem(query, spec.id_param, spec.params, spec.valid_id)
        if problem is not None:
            self._lines.note("link_problem", who, f"open link: {problem}")
            return Arrival("bad_id", id_param=spec.id_param)
        rid = query[spec.id_param] or ""
        params = {k: v for k in spec.params if (v := query.get(k)) is not None}
        study = self.protocol.name
        with self._lock, self.store.locked():
            try:
                entry = recruitment_ids.entry(self.store.root, study, rid)
                if self._stopped:
                    self._stopped = False
                    log.warning("open link: %s is back: the open link is open again", RECRUITMENT)
                if entry is not None:
                    pid = entry["participant"]
                    if not self._theirs(entry, query, cookie):
                        if pid not in self._refused:
                            self._refused.add(pid)
                            log.warning(
                                "open link: refused to resume %s: another session ID and not "
                                "the cookie of their first arrival (open elsewhere)", pid,
                            )  # fmt: skip
                        return Arrival("elsewhere")
                    record = self.store.load(pid)
                    if record is None:
                        raise RecordUnreadable(f"{pid}: participant.json missing")
                    return Arrival("resumed", record)
                total = recruitment_ids.count(self.store.root, study)
            except recruitment_ids.RecruitmentFileMissing as e:
                if not self._stopped:
                    self._stopped = True
                    log.error("open link stopped: %s", e)
                return Arrival("unavailable")
            except (recruitment_ids.RecruitmentFileUnreadable, RecordUnreadable, OSError) as e:
                log.error("open link: %s", e)
                return Arrival("unavailable")
            if total >= self.limits.max_participants:
                self._lines.note("full", who, (
                    f"open link: refused a new participant: {total} created from the open link, "
                    f"the limit is {self.limits.max_participants} (serve --open-link-max)"
                ))  # fmt: skip
                return Arrival("full")
            now = self._clock()
            refused = open_link_limits.refusal(self.store.root, study, address, self.limits, now)
            if refused is not None:
                self._lines.note(
                    refused[0], who, f"open link: refused a new participant: {refused[1]}"
                )
                return Arrival(refused[0])
            # The file exists before the first open-link participant: from then on, its absence
            # is damage (read_ids), never taken as an empty study.
            recruitment_ids.ensure_file(self.store.root)
            by = recruitment_ids.created_by(spec.platform, study)
            record, token = self.store.create(self.protocol, created_by=by)
            secret = secrets.token_urlsafe(24)
            recruitment_ids.add(self.store.root, study, rid, record.id, params, _sha256(secret))
            try:
                open_link_limits.note_created(self.store.root, study, address, now)
            except OSError as e:  # they exist and are mapped: only this count is lost
                log.error("open link: creation not counted: %s", e)
        log.info("open link: created %s", record.id)
        return Arrival("created", record, token, cookie=secret)

    def _theirs(self, entry: dict, query: dict[str, str], cookie: str) -> bool:
        """Whether this arrival is the participant of ``entry``: the session parameter of their
        first arrival, or the cookie set in its browser. An entry holding neither (made before
        either was kept) has nothing to tell them apart by, and resumes as before."""
        param = SESSION_PARAMS.get(self.protocol.recruitment.platform, "")
        params = entry.get("params") if isinstance(entry.get("params"), dict) else {}
        first = params.get(param, "") if param else ""
        if first and hmac.compare_digest(query.get(param) or "", first):
            return True
        kept = entry.get("cookie_sha256", "")
        if kept and cookie and hmac.compare_digest(_sha256(cookie), kept):
            return True
        return not first and not kept


def link_problem(
    query: dict[str, str | None],
    id_param: str,
    params: tuple[str, ...],
    valid_id: Callable[[str], bool],
) -> str | None:
    """What is wrong with the open link's own parameters in ``query`` (one log line, never a
    value: the ID is personal data), or None. The ID must be there in its form; the study and
    the platform's other parameters, when there, once each and of ``VALUE_RE``'s form."""
    for name in (STUDY_PARAM, id_param, *params):
        if name not in query:
            if name == id_param:
                return f"{id_param} missing"
            continue
        value = query[name]
        if value is None:
            return f"{name} given twice or over-long: the link is refused"
        ok = valid_id(value) if name == id_param else VALUE_RE.fullmatch(value) is not None
        if not ok:
            return f"{name} malformed ({len(value)} characters): the link is refused"
    return None
