"""A training's cache key and where a finished training lies: the contract ``sweep`` and
``simulate`` share.

A pretraining (``PretrainConfig.train``) is a pure function of ``training_inputs``: every
``PretrainConfig`` field that changes its result (alpha resolved; the full pilot by its sha256,
not its path; not ``out``, ``quiet``, ``save_every``, nor the bonus's settings without a bonus or
``eval_episodes`` without selection evaluations), the DQN config, and the code
(``code_inputs``: the commit, the sha256 of the ``study_server`` source, torch / numpy /
gymnasium / Box2D versions). The sha256 of those inputs is the training's cache key. Its
checkpoint goes to ``<dir>/<stem>-<key[:12]>.pt``, with ``pretrain``'s manifest beside it plus
``cache_key`` and ``cache_inputs``, so:

- a finished training is never trained again: the manifest beside its path says ``complete``,
  holds its key, and records the sha256 the checkpoint has (``finished``); one finished under
  another stem in the same folder (``simulate`` and ``sweep`` name theirs differently) is found
  by its key and used where it is;
- anything else at a path (killed before its manifest was written, a manifest of other inputs, a
  checkpoint that is not the one its manifest names) is trained again and overwritten;
- a training killed mid-way goes on from its last save, ``resume_path`` beside the checkpoint.

A dirty tree: the key holds the source's sha256 beside the commit, so trainings made with
uncommitted edits to ``study_server/`` are cached under exactly that code, any further edit trains
afresh, and the manifest's ``code_version`` says ``dirty`` as ``pretrain``'s does. Edits outside
the package (tests, docs) change no training and do not enter the key.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from study_server.copilot.checkpoint import manifest_path
from study_server.copilot.full_pilot import NEEDS_FULL_PILOT
from study_server.copilot.train import WHERE_IT_WRITES, PretrainConfig
from study_server.provenance import sha256_bytes, sha256_file, source_sha256, startup_git_version

# PretrainConfig fields that do not change what is trained (full_pilot enters by its sha256).
NOT_IN_KEY = (*WHERE_IT_WRITES, "full_pilot")  # the full pilot enters by its sha256
# The bonus's settings (PretrainConfig.control): without a bonus (c_emp = 0) they change nothing,
# so the no-emp copilot of runs that differ only in them is one training.
BONUS_FIELDS = ("estimator", "n_rollouts", "horizon", "settled_velocity_iterations")
# Libraries whose version can change a training's floating-point result.
LIBRARIES = ("torch", "numpy", "gymnasium", "Box2D")


def libraries() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def code_inputs() -> dict:
    """What of the code decides a training's result (see the module docstring)."""
    return {
        "commit": startup_git_version()["commit"],
        "source_sha256": source_sha256(),
        "libraries": libraries(),
    }


def training_inputs(cfg: PretrainConfig, code: dict, full_pilot_sha256: str | None) -> dict:
    """Everything ``cfg.train()`` depends on; its canonical JSON's sha256 is the cache key."""
    config = {k: v for k, v in asdict(cfg).items() if k not in NOT_IN_KEY}
    config["alpha"] = float(cfg.resolved_alpha())
    # 0 and 0.0 are one training (TOML and the command line may give either).
    config["c_emp"], config["lr"] = float(cfg.c_emp), float(cfg.lr)
    if not cfg.control().uses_bonus:
        config.update(dict.fromkeys(BONUS_FIELDS))
        # Where rollouts run matters only where they run: one no-emp training for every mode.
        config["original"] = {**config["original"], "rollouts": None}
    if cfg.eval_every <= 0:  # no selection evaluations: their size changes nothing
        config["eval_episodes"] = None
    if not cfg.original.step_reward_selection:  # the original's checks are not made
        config["checkpoint_every"] = None
    return {
        "config": config,
        "dqn": cfg.dqn().to_dict(),
        "full_pilot_sha256": full_pilot_sha256,
        "code": code,
    }


def cache_key(inputs: dict) -> str:
    return sha256_bytes(json.dumps(inputs, sort_keys=True, separators=(",", ":")).encode())


@dataclass
class Training:
    """One training of a sweep: its config (``out`` = where it goes), inputs and key."""

    config: PretrainConfig
    inputs: dict
    key: str

    @property
    def path(self) -> Path:
        return Path(self.config.out)

    @property
    def name(self) -> str:
        c = self.config
        return f"{c.pilot} c_emp={c.c_emp:g} seed {c.seed} ({self.path.name})"


@dataclass
class TrainingResult:
    """What a worker sends back: the checkpoint's bytes and its manifest (nothing written yet)."""

    key: str
    checkpoint: bytes
    manifest: dict


def default_stem(cfg: PretrainConfig) -> str:
    tag = cfg.original.tag(with_rollouts=cfg.control().uses_bonus)
    return f"{cfg.pilot}_cemp{cfg.c_emp:g}_s{cfg.seed}" + (f"_{tag}" if tag else "")


def plan(
    configs: Sequence[PretrainConfig],
    out_dir: str | os.PathLike,
    stems: Sequence[str] | None = None,
) -> list[Training]:
    """The trainings of ``configs`` (same order), each at ``<out_dir>/<stem>-<key[:12]>.pt``.

    Configs with one key share one ``Training`` (it is trained once). A full pilot that is not
    there is a one-line SystemExit (its sha256 is part of the key).
    """
    code = code_inputs()
    full_sha: dict[str, str] = {}
    by_key: dict[str, Training] = {}
    out: list[Training] = []
    for i, cfg in enumerate(configs):
        sha = None
        if cfg.pilot in NEEDS_FULL_PILOT:
            if cfg.full_pilot not in full_sha:
                try:
                    full_sha[cfg.full_pilot] = sha256_file(cfg.full_pilot)
                except OSError as e:
                    raise SystemExit(
                        f"{cfg.full_pilot}: cannot read the full pilot's checkpoint (the "
                        f"{cfg.pilot} pilot needs it): {e.strerror or e}"
                    ) from None
            sha = full_sha[cfg.full_pilot]
        inputs = training_inputs(cfg, code, sha)
        key = cache_key(inputs)
        if key not in by_key:
            stem = stems[i] if stems is not None else default_stem(cfg)
            path = Path(out_dir) / f"{stem}-{key[:12]}.pt"
            if not path.exists():
                path = _finished_elsewhere(cfg, inputs, key, out_dir) or path
            by_key[key] = Training(replace(cfg, out=str(path)), inputs, key)
        out.append(by_key[key])
    return out


def _finished_elsewhere(cfg, inputs: dict, key: str, out_dir) -> Path | None:
    """A finished training of ``key`` in ``out_dir`` under another stem (``sweep`` and
    ``simulate`` name their checkpoints differently; the key alone says what was trained)."""
    for path in sorted(Path(out_dir).glob(f"*-{key[:12]}.pt")):
        if finished(Training(replace(cfg, out=str(path)), inputs, key)) is not None:
            return path
    return None


def finished(t: Training) -> dict | None:
    """The manifest of ``t`` when its training is finished at ``t.path``, else None."""
    try:
        manifest = json.loads(manifest_path(t.path).read_text())
        digest = sha256_file(t.path)
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict):
        return None
    ok = manifest.get("complete") is True and manifest.get("cache_key") == t.key
    return manifest if ok and manifest.get("checkpoint_sha256") == digest else None


def resume_path(checkpoint: Path) -> Path:
    """Where a sweep's training saves its state while it runs: ``<stem>.resume.pt`` beside it."""
    return checkpoint.with_name(checkpoint.stem + ".resume.pt")
