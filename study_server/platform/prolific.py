"""The Prolific API calls this project makes, as its API reference documents them
(https://docs.prolific.com/api-reference, "Prolific API for Data Collectors", OpenAPI version
1.0.0, read 2026-12-25):

- ``GET /api/v1/studies/{study}/submissions/``: the study's submissions (``results``: ``id`` = the
  SESSION_ID the study link got, ``participant_id``, ``status`` among ``RESERVED``, ``ACTIVE``,
  ``TIMED-OUT``, ``AWAITING REVIEW``, ``APPROVED``, ``RETURNED``, ``REJECTED``, ``SCREENED OUT``,
  ``return_requested``); pages followed through ``_links.next.href`` where there are several.
- ``GET /api/v1/submissions/{id}/``: one submission, with ``bonus_payments`` (cents paid).
- ``POST /api/v1/submissions/{id}/transition/`` with ``{"action": "APPROVE"}`` (idempotent, says
  the reference), or ``{"action": "COMPLETE", "completion_code": ...}`` with a screen-out code of
  a workspace that has in-study screening.
- ``POST /api/v1/submissions/{id}/request-return/`` with ``{"request_return_reasons": [...]}``.
- ``POST /api/v1/submissions/bonus-payments/`` with ``{"study_id", "csv_bonuses":
  "<submission id>,<amount>\\n..."}`` (amounts in the study's currency, e.g. ``1.25``): sets up a
  bulk bonus payment and answers its ``id`` (nothing is paid yet);
  ``POST /api/v1/bulk-bonus-payments/{id}/pay/`` pays it (**not idempotent**: each call pays).

Every request carries ``Authorization: Token <token>``. A 429 (rate limit) is waited out
(``Retry-After``, else doubling from 1 s) and sent again: the platform refused it, so nothing
was done. Any other failure raises ``ApiError`` (one line): the caller stops there.
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from typing import Any

from study_server.platform.audit import AuditFile

DEFAULT_API = "https://api.prolific.com"
MAX_429_RETRIES = 6
MAX_WAIT_S = 60.0  # the longest Retry-After obeyed (a longer one is capped, then retried)
PAGE_SIZE = 100
MAX_PAGES = 1000
LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")


class ApiError(RuntimeError):
    """A call the platform did not answer with success (status None: no answer at all)."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


def check_api_url(url: str) -> str:
    """``url`` without a trailing slash; ValueError unless https, or http on loopback (the
    token must not cross a network in clear)."""
    parts = urllib.parse.urlsplit(url)
    loopback = parts.hostname in LOOPBACK
    if parts.scheme != "https" and not (parts.scheme == "http" and loopback):
        raise ValueError(f"--api-url must be https:// (http only on loopback), got {url!r}")
    if parts.query or parts.fragment or not parts.hostname:
        raise ValueError(f"--api-url must be a bare address, got {url!r}")
    return url.rstrip("/")


class ProlificClient:
    """Calls on ``base`` with ``token``; each one recorded in ``audit`` (None: a dry run's
    read-only calls, recorded nowhere)."""

    def __init__(
        self,
        base: str,
        token: str,
        audit: AuditFile | None = None,
        *,
        sleep: Callable[[float], None] = time.sleep,
        timeout_s: float = 30.0,
    ):
        self.base = check_api_url(base)
        self._token = token
        self.audit = audit
        self.sleep = sleep
        self.timeout_s = timeout_s
        self.waited_s = 0.0  # time spent waiting out 429s (reported at the end)

    def __repr__(self) -> str:  # never the token
        return f"ProlificClient({self.base!r})"

    # ---- the calls
    def submissions(self, study: str) -> list[dict]:
        path = f"/api/v1/studies/{_seg(study)}/submissions/?page_size={PAGE_SIZE}"
        out: list[dict] = []
        for _ in range(MAX_PAGES):
            body = self._send("list_submissions", "GET", path, None, {})
            results = body.get("results") if isinstance(body, dict) else None
            if not isinstance(results, list):
                raise ApiError(f"GET {path}: answer has no results list")
            out.extend(r for r in results if isinstance(r, dict))
            nxt = ((body.get("_links") or {}).get("next") or {}).get("href")
            if not nxt:
                return out
            parts = urllib.parse.urlsplit(nxt)
            path = parts.path + (f"?{parts.query}" if parts.query else "")
        raise ApiError(f"more than {MAX_PAGES} pages of submissions")

    def submission(self, sid: str) -> dict:
        return self._send("get_submission", "GET", f"/api/v1/submissions/{_seg(sid)}/", None, {})

    def approve(self, sid: str, participant: str) -> dict:
        return self._post(
            "approve", f"/api/v1/submissions/{_seg(sid)}/transition/", {"action": "APPROVE"},
            participant=participant, submission=sid,
        )  # fmt: skip

    def screen_out(self, sid: str, code: str, participant: str) -> dict:
        body = {"action": "COMPLETE", "completion_code": code}
        return self._post(
            "screen_out", f"/api/v1/submissions/{_seg(sid)}/transition/", body,
            participant=participant, submission=sid,
        )  # fmt: skip

    def request_return(self, sid: str, reasons: list[str], participant: str) -> dict:
        return self._post(
            "request_return", f"/api/v1/submissions/{_seg(sid)}/request-return/",
            {"request_return_reasons": reasons}, participant=participant, submission=sid,
        )  # fmt: skip

    def set_up_bonuses(self, study: str, csv_bonuses: str, rows: list[dict]) -> dict:
        body = {"study_id": study, "csv_bonuses": csv_bonuses}
        return self._post("bonus_setup", "/api/v1/submissions/bonus-payments/", body, rows=rows)

    def pay_bonuses(self, bulk_id: str, rows: list[dict]) -> dict:
        path = f"/api/v1/bulk-bonus-payments/{_seg(bulk_id)}/pay/"
        return self._post("bonus_pay", path, None, rows=rows)

    # ---- the transport
    def _post(self, what: str, path: str, body: Any, **who: Any) -> Any:
        return self._send(what, "POST", path, body, who)

    def _send(self, what: str, method: str, path: str, body: Any, who: dict) -> Any:
        wait = 1.0
        for attempt in range(MAX_429_RETRIES + 1):
            status, answer, retry_after = self._once(what, method, path, body, who)
            if status == 429 and attempt < MAX_429_RETRIES:
                pause = min(retry_after if retry_after is not None else wait, MAX_WAIT_S)
                self.waited_s += pause
                self.sleep(pause)
                wait *= 2
                continue
            if status is not None and 200 <= status < 300:
                return answer
            detail = _short(answer)
            raise ApiError(f"{method} {path}: {status} {detail}".rstrip(), status)
        raise AssertionError("unreachable")

    def _once(self, what: str, method: str, path: str, body: Any, who: dict):
        call = self.audit.call(what, method, path, body, **who) if self.audit else 0
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Authorization", f"Token {self._token}")
        req.add_header("Accept", "application/json")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                status, raw, headers = resp.status, resp.read(), resp.headers
        except urllib.error.HTTPError as e:
            status, raw, headers = e.code, e.read(), e.headers
        except (urllib.error.URLError, OSError) as e:  # no answer: sent or not, nobody knows
            why = str(getattr(e, "reason", e))
            if self.audit:
                self.audit.answer(call, None, error=why)
            raise ApiError(f"{method} {path}: no answer ({why})") from None
        answer = _json(raw)
        if self.audit:
            self.audit.answer(call, status, answer)
        return status, answer, _retry_after(headers.get("Retry-After"))


def _seg(value: str) -> str:
    return urllib.parse.quote(value, safe="")


def _json(raw: bytes) -> Any:
    try:
        return json.loads(raw) if raw else None
    except ValueError:
        return raw[:200].decode("utf-8", "replace")


def _retry_after(value: str | None) -> float | None:
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None  # an HTTP date: doubling is close enough


def _short(answer: Any, n: int = 160) -> str:
    text = answer if isinstance(answer, str) else json.dumps(answer)
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 3] + "..."
