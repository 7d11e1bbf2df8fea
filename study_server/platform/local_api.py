"""A stand-in for the Prolific API on loopback, speaking the shapes ``prolific.py`` cites, for
tests and rehearsals (the real platform is never reached from a test).

It holds one study's submissions and does what the reference says each call does: a transition
to APPROVED (ignored when repeated), COMPLETE with a screen-out code (``SCREENED OUT``), a return
request (``return_requested`` set), a bulk bonus set-up (answers its ``id``, pays nothing) and its
pay (adds the amounts to each submission's ``bonus_payments``; each call pays again, as the
reference warns). Every request is kept in ``requests``; ``faults`` make the next matching
request fail (``429`` with ``Retry-After: 0``, ``500``) or hang after it was carried out (``hang``:
the answer never comes, as when the caller is killed mid-call).
"""

from __future__ import annotations

import json
import re
import secrets
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

PAGE = 2  # submissions per page (small, so that paging is exercised)


class LocalProlific:
    """``with LocalProlific(token, study, submissions) as api: api.url ...``"""

    def __init__(self, token: str, study: str, submissions: list[dict], screen_out_code: str = ""):
        self.token, self.study = token, study
        self.screen_out_code = screen_out_code
        self.subs = {
            s["id"]: {"bonus_payments": [], "return_requested": None, **s} for s in submissions
        }
        self.bulks: dict[str, dict] = {}
        self.requests: list[tuple[str, str, Any]] = []
        self.faults: list[tuple[str, str]] = []  # (path regex, "429" | "500" | "hang")
        self.hung = threading.Event()
        self._lock = threading.Lock()
        self._release = threading.Event()
        api = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):  # quiet
                pass

            def do_GET(self):
                api._handle(self, "GET")

            def do_POST(self):
                api._handle(self, "POST")

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> LocalProlific:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._release.set()
        self.server.shutdown()
        self.server.server_close()

    def paid(self, sid: str) -> list[int]:
        return list(self.subs[sid]["bonus_payments"])

    def count(self, method: str, pattern: str) -> int:
        return sum(1 for m, p, _ in self.requests if m == method and re.search(pattern, p))

    # ---- one request
    def _handle(self, h: BaseHTTPRequestHandler, method: str) -> None:
        length = int(h.headers.get("Content-Length") or 0)
        raw = h.rfile.read(length) if length else b""
        try:
            body = json.loads(raw) if raw else None
        except ValueError:
            return self._send(h, 400, {"error": "body is not JSON"})
        parts = urlsplit(h.path)
        with self._lock:
            self.requests.append((method, parts.path, body))
            fault = next((f for f in self.faults if re.search(f[0], parts.path)), None)
            if fault is not None and fault[1] != "hang":
                self.faults.remove(fault)
        if h.headers.get("Authorization") != f"Token {self.token}":
            return self._send(h, 401, {"error": {"detail": "Invalid token."}})
        if fault is not None and fault[1] == "429":
            return self._send(h, 429, {"error": "Too many requests"}, {"Retry-After": "0"})
        if fault is not None and fault[1] == "500":
            return self._send(h, 500, {"error": "Server error"})
        with self._lock:
            status, answer = self._route(method, parts.path, parse_qs(parts.query), body)
        if fault is not None:  # "hang": done, but the answer never comes
            with self._lock:
                self.faults.remove(fault)
            self.hung.set()
            self._release.wait()
            return
        self._send(h, status, answer)

    def _send(self, h, status: int, answer: Any, headers: dict | None = None) -> None:
        data = json.dumps(answer).encode()
        try:
            h.send_response(status)
            h.send_header("Content-Type", "application/json")
            h.send_header("Content-Length", str(len(data)))
            for k, v in (headers or {}).items():
                h.send_header(k, v)
            h.end_headers()
            h.wfile.write(data)
        except OSError:  # the caller went away
            pass

    def _route(self, method: str, path: str, query: dict, body: Any) -> tuple[int, Any]:
        if method == "GET" and (m := re.fullmatch(r"/api/v1/studies/([^/]+)/submissions/", path)):
            if m.group(1) != self.study:
                return 404, {"error": "Not found"}
            page = int(query.get("page", ["1"])[0])
            subs = list(self.subs.values())
            chunk = subs[(page - 1) * PAGE : page * PAGE]
            more = page * PAGE < len(subs)
            nxt = {"href": f"{self.url}{path}?page={page + 1}"} if more else {"href": None}
            results = [_short(s) for s in chunk]
            return 200, {"results": results, "_links": {"next": nxt}, "meta": {"count": len(subs)}}
        if method == "GET" and (m := re.fullmatch(r"/api/v1/submissions/([^/]+)/", path)):
            s = self.subs.get(m.group(1))
            return (200, dict(s)) if s else (404, {"error": "Not found"})
        if method == "POST" and (
            m := re.fullmatch(r"/api/v1/submissions/([^/]+)/transition/", path)
        ):
            return self._transition(m.group(1), body or {})
        if method == "POST" and (
            m := re.fullmatch(r"/api/v1/submissions/([^/]+)/request-return/", path)
        ):
            s = self.subs.get(m.group(1))
            if s is None:
                return 404, {"error": "Not found"}
            if not (body or {}).get("request_return_reasons"):
                return 400, {"error": {"request_return_reasons": ["This field is required."]}}
            s["return_requested"] = s["return_requested"] or "2026-12-25T00:00:00Z"
            return 200, {k: s[k] for k in ("id", "status", "participant", "return_requested")}
        if method == "POST" and path == "/api/v1/submissions/bonus-payments/":
            return self._set_up((body or {}).get("study_id"), (body or {}).get("csv_bonuses", ""))
        if method == "POST" and (
            m := re.fullmatch(r"/api/v1/bulk-bonus-payments/([^/]+)/pay/", path)
        ):
            bulk = self.bulks.get(m.group(1))
            if bulk is None:
                return 404, {"error": "Not found"}
            for sid, cents in bulk["rows"]:  # not idempotent: every call pays
                self.subs[sid]["bonus_payments"].append(cents)
            return 202, "Successfully received bonus payments request."
        return 404, {"error": "Not found"}

    def _transition(self, sid: str, body: dict) -> tuple[int, Any]:
        s = self.subs.get(sid)
        if s is None:
            return 404, {"error": "Not found"}
        action = body.get("action")
        if action == "APPROVE":
            if s["status"] not in ("AWAITING REVIEW", "APPROVED"):
                return 400, {"error": {"detail": f"cannot approve a submission {s['status']}"}}
            s["status"] = "APPROVED"  # a repeat is ignored, as documented
        elif action == "COMPLETE":
            if not self.screen_out_code or body.get("completion_code") != self.screen_out_code:
                return 400, {"error": {"detail": "unknown completion code"}}
            if s["status"] not in ("ACTIVE", "AWAITING REVIEW", "SCREENED OUT"):
                return 400, {"error": {"detail": f"cannot complete a submission {s['status']}"}}
            s["status"] = "SCREENED OUT"
        else:
            return 400, {"error": {"action": [f"not a valid choice: {action!r}"]}}
        return 200, {k: s[k] for k in ("id", "status", "participant", "study_id")}

    def _set_up(self, study: Any, csv: str) -> tuple[int, Any]:
        if study != self.study:
            return 400, {"error": {"study_id": ["unknown study"]}}
        rows = []
        for line in str(csv).splitlines():
            sid, _, amount = line.partition(",")
            if sid not in self.subs or not re.fullmatch(r"\d+\.\d\d", amount):
                return 400, {"error": {"csv_bonuses": [f"incorrect line {line!r}"]}}
            rows.append((sid, int(amount.replace(".", ""))))
        bulk_id = secrets.token_hex(12)
        self.bulks[bulk_id] = {"rows": rows}
        total = sum(c for _, c in rows)
        fees = round(total * 0.333)
        return 201, {"id": bulk_id, "study": study, "amount": total, "fees": fees,
                     "total_amount": total + fees}  # fmt: skip


def _short(s: dict) -> dict:
    keys = ("id", "participant_id", "status", "started_at", "completed_at", "study_code",
            "return_requested")  # fmt: skip
    return {k: s.get(k) for k in keys}
