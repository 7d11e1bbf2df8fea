"""Checkpoints: a Q-network's weights in one small ``.pt`` file plus a JSON manifest beside it.

- The ``.pt`` file is ``torch.save`` of a plain dict (format tag, network shape, state dict, a
  little metadata), so ``torch.load(weights_only=True)`` reads it without running pickled code.
- Writes are atomic: bytes go to a temp file in the same folder, are fsync'ed, then renamed over
  the target (and the folder fsync'ed), so a crash leaves either the old file or the new one.
- The sha256 of the file's bytes names the weights; the manifest (``x.pt`` -> ``x.json``) records
  it together with whatever the writer wants to keep (command line, config, code version, ...).
  ``load_checkpoint`` checks the hash against the manifest when there is one.
- A learner-state file (``save_learner_state``) holds the rest of a training run in progress
  (target weights, Adam, update count, sampler RNG), so a resumed fine-tune continues exactly.
"""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import torch

from study_server.copilot.network import DuelingQNet
from study_server.provenance import atomic_write_bytes, portable_command, sha256_bytes
from study_server.writes import atomic_write_json  # imported from here too (manifests)

FORMAT = "study_server.qnet/1"
LEARNER_FORMAT = "study_server.learner/1"


def manifest_path(path: str | os.PathLike) -> Path:
    return Path(path).with_suffix(".json")


def qnet_bytes(net: DuelingQNet, meta: dict | None = None) -> bytes:
    """The checkpoint file's bytes for ``net``: the same weights give the same bytes."""
    payload = {
        "format": FORMAT,
        "obs_dim": net.obs_dim,
        "n_actions": net.n_actions,
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "meta": meta or {},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_qnet(path: str | os.PathLike, net: DuelingQNet, manifest: dict | None = None) -> str:
    """Atomically write ``net`` to ``path`` and, if given, ``manifest`` (+ the sha256) beside it.

    Returns the sha256 hex digest of the written file.
    """
    data = qnet_bytes(net)
    digest = sha256_bytes(data)
    atomic_write_bytes(path, data)
    if manifest is not None:
        atomic_write_json(manifest_path(path), {**manifest, "checkpoint_sha256": digest})
    return digest


def load_qnet(
    path: str | os.PathLike, verify: bool = True, shape: tuple[int, int] | None = None
) -> tuple[DuelingQNet, str]:
    """Load a network saved by ``save_qnet``; returns ``(net, sha256 of the file)``.

    With ``verify`` and a manifest beside the file, a hash mismatch is an error (the weights are
    not the ones the manifest describes). ``shape`` = ``(obs_dim, n_actions)`` refuses a file of
    another shape before the network is built (a forged ``obs_dim`` must not allocate gigabytes).
    """
    data = Path(path).read_bytes()
    digest = sha256_bytes(data)
    mpath = manifest_path(path)
    if verify and mpath.exists():
        expected = json.loads(mpath.read_text()).get("checkpoint_sha256")
        if expected is not None and expected != digest:
            raise ValueError(f"{path}: sha256 {digest} does not match its manifest ({expected})")
    payload = _payload(data, path, FORMAT)
    found = (int(payload["obs_dim"]), int(payload["n_actions"]))
    if shape is not None and found != tuple(shape):
        raise ValueError(
            f"{path}: a {found[0]} -> {found[1]} network, not {shape[0]} -> {shape[1]}"
        )
    net = DuelingQNet(*found)
    net.load_state_dict(payload["state_dict"])
    return net, digest


def learner_bytes(state: dict) -> bytes:
    """The bytes of a learner-state file (``DQNLearner.training_state``): same state, same bytes."""
    buf = io.BytesIO()
    torch.save({"format": LEARNER_FORMAT, "state": state}, buf)
    return buf.getvalue()


def save_learner_state(path: str | os.PathLike, state: dict) -> str:
    """Atomically write a learner state; returns the file's sha256."""
    data = learner_bytes(state)
    atomic_write_bytes(path, data)
    return sha256_bytes(data)


def load_learner_state(path: str | os.PathLike, expected_sha256: str | None = None) -> dict:
    """Read a learner state written by ``save_learner_state`` (hash checked when given)."""
    data = Path(path).read_bytes()
    digest = sha256_bytes(data)
    if expected_sha256 is not None and digest != expected_sha256:
        raise ValueError(f"{path}: sha256 {digest} != {expected_sha256} recorded")
    return _payload(data, path, LEARNER_FORMAT)["state"]


def _payload(data: bytes, path: str | os.PathLike, fmt: str) -> dict:
    """The dict in a file's bytes, refused unless it is tagged ``fmt`` (no pickled code runs)."""
    payload = torch.load(io.BytesIO(data), weights_only=True)
    if payload.get("format") != fmt:
        raise ValueError(f"{path}: not a {fmt} file (format={payload.get('format')!r})")
    return payload


def command_line() -> list[str]:
    """This process's command, as manifests record it (``provenance.portable_command``)."""
    return portable_command(sys.argv)
