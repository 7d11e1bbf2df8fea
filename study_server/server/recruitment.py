"""The protocol's ``[recruitment]`` table: one open study link for a recruiting platform.

With the table, ``/?study=<protocol name>&PROLIFIC_PID=...`` (the link the platform sends its
participants to) creates a participant on arrival (``open_link.OpenLink``) and the session ends
with the platform's codes; without it the study has no open link and only the personal
``?p=<token>`` links work. Layout::

    [recruitment]
    platform = "prolific"              # or "custom": which URL parameters carry what (PRESETS)
    completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
    completion_code = "C1A2B3C4"       # the finished participant is sent to completion_url
    screened_out_code = "S9X8Y7Z6"     # optional: shown to whoever the device check screens out
    withdrawn_code = "W1W2W3W4"        # optional: shown once the experimenter withdrew them
    abandoned_code = "A1A2A3A4"        # optional: shown once a break passed max_break_s
    timed_out_code = "T1T2T3T4"        # optional: shown once the session passed max_session_s
    screen_out = "return_request"      # how `study-server prolific` screens out (SCREEN_OUT)
    # id_param / params: only to name other URL parameters than the platform's ("custom")

    [recruitment.bonus]                # optional: the bonus rule (study_server/platform/bonus.py)
    per_landing = 0.05
    max = 1.00

The recruiting ID (the value of ``id_param``) is personal data: it is kept only in the data
folder's ``recruitment.json`` (``recruitment_ids``), never in events, recordings or exports.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from study_server.platform.bonus import BonusRule, parse_bonus

# (ID parameter, the others read with it, the ID's form) per platform. Prolific's IDs are 24 hex
# digits. Only Prolific and custom links: MTurk's ExternalQuestion flow (a preview without a
# worker ID, the finished page submitting to turkSubmitTo with the assignment ID) is not built,
# so a protocol naming it fails at load rather than half-working (NOT_SUPPORTED).
PRESETS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "prolific": ("PROLIFIC_PID", ("STUDY_ID", "SESSION_ID"), r"[0-9a-f]{24}"),
    "custom": ("", (), r"[A-Za-z0-9_-]{1,64}"),
}
NOT_SUPPORTED = {
    "mturk": "MTurk is not supported (its ExternalQuestion flow is not implemented): use "
    '"prolific", or "custom" with id_param for a link of your own',
}
PARAM_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,39}")
# What a platform's other parameters may hold (they are only stored, for payment).
VALUE_RE = re.compile(r"[A-Za-z0-9_.:-]{1,128}")
CODE_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
STUDY_PARAM = "study"  # /?study=<protocol name>: the open link of the protocol served
CODE_KINDS = ("completion", "screened_out", "withdrawn", "abandoned", "timed_out")
# How a participant the device check screened out is ended on the platform: "in_study" where the
# workspace has Prolific's in-study screening (the submission is completed with screened_out_code,
# set up there with the screen-out action), otherwise "return_request" (they are asked to return).
SCREEN_OUT = ("return_request", "in_study")


@dataclass(frozen=True)
class RecruitmentSpec:
    """A validated ``[recruitment]`` table."""

    platform: str
    """"prolific" or "custom": which URL parameters carry the recruiting ID."""
    id_param: str
    """The URL parameter holding the recruiting ID (PROLIFIC_PID, or a custom link's own)."""
    params: tuple[str, ...]
    """Further URL parameters kept beside the ID in recruitment.json (STUDY_ID, SESSION_ID)."""
    id_pattern: str
    """The form a recruiting ID must have (a regular expression, matched whole)."""
    completion_url: str
    """Where a finished participant is sent; ``{code}`` becomes the code ("" = nowhere)."""
    codes: dict[str, str]
    """Code per kind (CODE_KINDS); a kind left out has none."""
    screen_out: str = "return_request"
    """How a screened-out participant is ended on the platform (SCREEN_OUT)."""
    bonus: BonusRule | None = None
    """The bonus rule ([recruitment.bonus]); None: no bonuses."""

    def valid_id(self, value: str) -> bool:
        return re.fullmatch(self.id_pattern, value) is not None

    def code(self, kind: str) -> str | None:
        return self.codes.get(kind)

    def url(self, kind: str) -> str | None:
        """The platform's address for ``kind``'s code: the completion URL with the code in it;
        for the other kinds only when the URL takes the code (``{code}``)."""
        code = self.codes.get(kind)
        if not self.completion_url or code is None:
            return None
        if "{code}" not in self.completion_url:
            return self.completion_url if kind == "completion" else None
        return self.completion_url.replace("{code}", code)


def parse_recruitment(t: Any) -> RecruitmentSpec:
    """The ``[recruitment]`` table read from ``t`` (protocol._Table); ProtocolError naming the
    key on any problem."""
    platform = t.get("platform", str, default="prolific")
    if platform in NOT_SUPPORTED:
        raise t.fail("platform", NOT_SUPPORTED[platform])
    if platform not in PRESETS:
        raise t.fail("platform", f"must be one of {tuple(PRESETS)}, got {platform!r}")
    preset_id, preset_params, pattern = PRESETS[platform]
    id_param = t.get("id_param", str, default=preset_id)
    if not PARAM_RE.fullmatch(id_param):
        raise t.fail(
            "id_param", f"must be a URL parameter name (letters, digits, _), got {id_param!r}"
        )
    params_raw = t.get("params", list, default=list(preset_params))
    for i, p in enumerate(params_raw):
        if not isinstance(p, str) or not PARAM_RE.fullmatch(p):
            raise t.fail("params", f"item {i} must be a URL parameter name, got {p!r}")
    params = tuple(params_raw)
    reserved = {id_param, STUDY_PARAM, "p"}
    if len(set(params)) != len(params) or reserved & set(params) or id_param in ("p", "study"):
        raise t.fail("params", f"must be distinct and not {sorted(reserved)}, got {params_raw!r}")
    if len(params) > 8:
        raise t.fail("params", f"at most 8 (they are stored for payment), got {len(params)}")
    url = t.get("completion_url", str, default="")
    if url and not re.fullmatch(r"https://[^\s\"'<>\\]{1,500}", url):
        raise t.fail("completion_url", f"must be an https:// address, got {url!r}")
    if url.replace("{code}", "").count("{") or url.replace("{code}", "").count("}"):
        raise t.fail("completion_url", "the only slot it may hold is {code}")
    codes: dict[str, str] = {}
    for kind in CODE_KINDS:
        code = t.get(f"{kind}_code", str, default=None)
        if code is None:
            continue
        if not CODE_RE.fullmatch(code):
            raise t.fail(f"{kind}_code", f"must be 1 to 64 letters, digits, _ or -, got {code!r}")
        codes[kind] = code
    if "completion" not in codes:
        raise t.fail("completion_code", "missing (what a finished participant is paid with)")
    screen_out = t.get("screen_out", str, default="return_request")
    if screen_out not in SCREEN_OUT:
        raise t.fail("screen_out", f"must be one of {SCREEN_OUT}, got {screen_out!r}")
    if screen_out == "in_study" and "screened_out" not in codes:
        raise t.fail("screen_out", '"in_study" needs screened_out_code (its screen-out code)')
    bonus = parse_bonus(t.sub("bonus")) if t.get("bonus", dict, default=None) is not None else None
    t.done()
    return RecruitmentSpec(platform, id_param, params, pattern, url, codes, screen_out, bonus)
