"""``participant.json``: the ``ParticipantRecord`` written once when a participant is created
(their token's hash, condition order and labels, seeds, the protocol's and texts' hashes), and
what it is made from (``hash_token``, ``participant_seeds``, ``texts_sha256``)."""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from study_server.server.protocol import Protocol

PID_RE = re.compile(r"^P(\d{3,})$")
SEED_NAMES = ("env", "pilot", "copilot", "empowerment")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class ParticipantRecord:
    """What ``participant.json`` holds; written once at creation, never changed."""

    id: str
    token_sha256: str
    order: tuple[str, ...]
    labels: dict[str, str]
    seeds: dict[str, int]
    protocol_sha256: str
    protocol_name: str
    code_version: str
    created: str
    # The comparison items are shown with their two copilots swapped (Protocol.survey_items);
    # records written before this field existed read as False (the wording as written).
    comparison_reversed: bool = False
    # sha256 of each text the participant reads (consent, instructions, debrief) as the protocol
    # held it at their creation: a text edited mid-study shows in `participant list` and the
    # report. Records written before this field existed read as {}.
    texts_sha256: dict[str, str] = field(default_factory=dict)

    @property
    def number(self) -> int:
        """The participant's number: 7 for ``P007``."""
        return int(self.id[1:])

    def to_json(self) -> dict:
        d = asdict(self)
        d["order"] = list(self.order)
        return d

    @classmethod
    def from_json(cls, d: Any) -> ParticipantRecord:
        """The record in ``d``; ``ValueError`` naming the first field missing or malformed (so a
        damaged file is reported, never half-used: its token hash and order decide who is who)."""
        if not isinstance(d, dict):
            raise ValueError(f"not a JSON object but {type(d).__name__}")

        def get(name: str, kind: type, ok: Any = None) -> Any:
            if name not in d:
                raise ValueError(f"no field {name!r}")
            v = d[name]
            if not isinstance(v, kind) or isinstance(v, bool) or (ok is not None and not ok(v)):
                raise ValueError(f"field {name!r} is malformed: {_short(v)}")
            return v

        order = get("order", list, lambda v: v and all(isinstance(c, str) for c in v))
        labels = get("labels", dict, lambda v: all(isinstance(x, str) for x in v.values()))
        if not set(order) <= set(labels):
            raise ValueError(f"field 'labels' lacks {sorted(set(order) - set(labels))}")
        seeds = get("seeds", dict, lambda v: all(isinstance(x, int) for x in v.values()))
        reversed_ = d.get("comparison_reversed", False)
        if not isinstance(reversed_, bool):
            raise ValueError(f"field 'comparison_reversed' is malformed: {_short(reversed_)}")
        texts = d.get("texts_sha256", {})
        if not isinstance(texts, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and SHA256_RE.match(v)
            for k, v in texts.items()
        ):
            raise ValueError(f"field 'texts_sha256' is malformed: {_short(texts)}")
        return cls(
            id=get("id", str, PID_RE.match),
            token_sha256=get("token_sha256", str, SHA256_RE.match),
            order=tuple(order),
            labels=dict(labels),
            seeds={k: int(v) for k, v in seeds.items()},
            protocol_sha256=get("protocol_sha256", str, SHA256_RE.match),
            protocol_name=get("protocol_name", str),
            code_version=get("code_version", str),
            created=get("created", str),
            comparison_reversed=reversed_,
            texts_sha256=dict(texts),
        )


def texts_sha256(protocol: Protocol) -> dict[str, str]:
    """sha256 of each of the protocol's texts (consent, instructions, debrief) as written."""
    return {k: hashlib.sha256(t.encode("utf-8")).hexdigest() for k, t in protocol.texts.items()}


def _short(v: Any, n: int = 40) -> str:
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def participant_seeds(protocol_seed: int, number: int) -> dict[str, int]:
    """Independent 32-bit seeds for each random stream, from the protocol seed and the number."""
    ss = np.random.SeedSequence(entropy=protocol_seed, spawn_key=(number,))
    values = ss.generate_state(len(SEED_NAMES), dtype=np.uint32)
    return {name: int(v) for name, v in zip(SEED_NAMES, values, strict=True)}
