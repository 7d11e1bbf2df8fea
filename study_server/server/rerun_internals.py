"""Where the recorder relies on the internals of the pinned rerun (rerun-sdk 0.41.0, pinned in
pyproject.toml and constraints.txt): each workaround in one place, for the next upgrade to check.

- In-memory recordings with the default blueprint (``sink_with_blueprint``, ``encoded``):
  rerun never writes to disk here. Its file sink on a full disk left a torn file and then blocked
  in ``flush`` and ``disconnect`` for good, so each recording is encoded in memory (a binary
  sink) and written by ``writes.atomic_write_bytes``. Built as rerun 0.41's ``save`` builds its
  blueprint (``create_in_memory_blueprint``), plus the disconnect that frees the blueprint stream
  once the sink has taken it (else it references itself through its sink and keeps two OS
  threads for good), and activated as well as made the default (``save`` only makes it the
  default, which the web viewer never showed).
- Threads (``release_streams``): rerun never drops a Python-made ``RecordingStream`` on its own
  (rerun issue #2116: it is only disconnected and parked, with its batcher and sink threads).
  Both leaks cost two OS threads per stream, about 50 per bot participant; the release gives
  them back after every file.
- One rerun job at a time in the process (``GATE``): the release flushes every stream of the
  process and, run while another thread was creating one, deadlocked (seen with 4 sessions in one
  process). An episode file waits at most for another's (tens of ms), and a session.rrd rebuild
  gives the gate up to any episode file that is waiting (``urgent_waiting``).

Every wait is bounded (``RERUN_TIMEOUT_S``): a stuck rerun fails the write instead of hanging it.
"""

from __future__ import annotations

import contextlib
import logging
import threading

from study_server.server.rrd_format import APPLICATION_ID, blueprint

log = logging.getLogger(__name__)

RERUN_VERSION = "0.41.0"  # what these workarounds were written and tested for
# Longest a rerun flush (encoding into memory: ~25 ms for 500 steps, ~1 s for a whole session
# on a loaded machine) or a wait for the process-wide rerun gate may take before it fails.
RERUN_TIMEOUT_S = 30.0


def sink_with_blueprint(stream, application_id: str = APPLICATION_ID):
    """Send ``stream`` to an in-memory rrd with ``blueprint()`` as its default blueprint; returns
    the sink (``encoded`` reads it). Nothing touches the disk."""
    from rerun import bindings

    bp = _blueprint_stream(application_id)
    storage = bindings.memory_recording(recording=bp.to_native())
    native = stream.to_native()
    sink = bindings.binary_stream(recording=native)
    # make_active: a viewer that receives the file as a stream (the web viewer through a gRPC
    # proxy) has drawn its automatic layout from the recording's first messages before the
    # blueprint arrives; a blueprint that is only the default would then never be shown.
    bindings.send_blueprint(storage, make_active=True, make_default=True, recording=native)
    bp.disconnect()
    return sink


def _blueprint_stream(application_id: str):
    import rerun as rr
    from rerun import bindings

    bp = rr.RecordingStream._from_native(
        bindings.new_blueprint(
            application_id=application_id,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    bp.set_time("blueprint", sequence=0)
    blueprint()._log_to_stream(bp)
    return bp


def encoded(stream, sink) -> bytes:
    """The complete rrd (footer included) of ``stream``, which is then closed; bounded waits."""
    stream.flush(timeout_sec=RERUN_TIMEOUT_S)
    stream.disconnect()
    return sink.read(flush=True, flush_timeout_sec=RERUN_TIMEOUT_S) or b""


def release_streams() -> None:
    """Free the threads of every RecordingStream nothing references any more.

    This is what ``rr.init`` does first. It flushes every stream of the process, so call it only
    holding ``GATE``, after the job's own streams went out of scope.
    """
    from rerun import bindings

    bindings.flush_and_cleanup_orphaned_recordings()


class Gate:
    """One rerun job at a time in this process; ``urgent`` waiters can make a rebuild yield."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._urgent = 0  # threads waiting with urgent=True (episode files, warm-up)
        self._count = threading.Lock()

    @contextlib.contextmanager
    def held(self, urgent: bool):
        """Hold the gate (``TimeoutError`` after ``RERUN_TIMEOUT_S``), releasing the streams
        the job left behind before it is let go."""
        if urgent:
            with self._count:
                self._urgent += 1
        try:
            got = self._lock.acquire(timeout=RERUN_TIMEOUT_S)
        finally:
            if urgent:
                with self._count:
                    self._urgent -= 1
        if not got:
            raise TimeoutError(f"another recording held rerun for {RERUN_TIMEOUT_S:.0f} s")
        try:
            yield
        finally:
            try:
                release_streams()  # the job's streams went out of scope with it
            finally:
                self._lock.release()

    def urgent_waiting(self) -> bool:
        return self._urgent > 0


GATE = Gate()


def warm_up() -> None:
    """The first recording with a blueprint in a process costs ~0.4 s; a recorder's thread pays
    it when it starts, not in its first ``end_episode``."""
    try:
        with GATE.held(urgent=True):
            _warm_up_once()
    except Exception:  # pragma: no cover - the real write will report the problem
        log.exception("rerun warm-up failed")


def _warm_up_once() -> None:
    import rerun as rr

    app = APPLICATION_ID + "-warmup"
    s = rr.RecordingStream(application_id=app)
    encoded(s, sink_with_blueprint(s, app))  # the blueprint is the slow part
