"""Live play's deferred empowerment bonuses, computed in a child process of their own.

A live episode defers its bonuses (``Episode(defer_bonus=True)``) and settles them after its last
step. Settling is the shadow rollouts of every state, about 0.8 ms each in pure Python (Box2D's
bindings), so 0.4 s of a 500-step episode during which the settling thread holds the GIL that
every other participant's game loop, page worker and viser's event loop also need: in
``bench --sections load`` (8 participants, the bonus on in both conditions) the settles were
about a third of the server's Python time, and the game loops' p99 interval rose with them.

``BonusPool`` sends each settle to one child process (``spawn``: the serving process has
threads; the child imports the env and the bonus, not torch or viser) with its own GIL and a
lower CPU priority (``NICE``), so the cores go to the game loops first and the settle takes the
time they leave. What travels is the episode's bonus object before any call (its config and its
seeded RNG: nothing computed yet), the terrain and the recorded snapshots; what comes back is
the bonuses and the RNG's state after them. The same calls on the same states in the same order
as ``Episode.settle_bonus`` makes in-process, so the same bits (``tests/test_episode.py``).

A child that died (killed, out of memory) or failed: that settle runs in-process instead, one
warning line says why, and the next settle starts a new child. Nothing waits forever: a settle
the child has not answered within ``TIMEOUT_S`` is computed in-process too. A serving process
that dies without closing the pool leaves no child behind: it exits once its parent is gone.
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Sequence

from study_server.lander.empowerment import EmpowermentBonus, TerrainSource, terrain_key
from study_server.lander.env import Snapshot

log = logging.getLogger(__name__)

NICE = 10  # the child's niceness: under CFS a nice-10 process gets about a tenth of a busy core
# A 1000-step settle takes about a second here; under full load and at nice 10, some more.
TIMEOUT_S = 60.0


def settle(
    bonus: EmpowermentBonus, terrain: TerrainSource, snaps: Sequence[Snapshot]
) -> tuple[list[float], dict]:
    """The bonuses at ``snaps`` on ``terrain``, in order, and the bonus RNG's state after them
    (what the child runs; ``BonusPool.settle`` runs it in-process when the child cannot)."""
    values = [float(bonus.from_snapshot(terrain, s)) for s in snaps]
    return values, bonus.rng.bit_generator.state


def _child_init(parent: int) -> None:
    try:
        os.nice(NICE)
    except OSError:  # not permitted here: the child still has its own GIL
        pass
    threading.Thread(target=_exit_with, args=(parent,), name="parent-watch", daemon=True).start()


def _exit_with(parent: int) -> None:
    """A serving process killed outright (SIGKILL, out of memory) cannot close its pool: the
    child, reparented, notices within a second and exits instead of idling on forever. (Not
    PR_SET_PDEATHSIG, as ``web/workers.py`` gives its workers: it fires when the *thread* that
    started the child ends, and here that is whichever session's worker settled first.)"""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


class BonusPool:
    """One child process settling bonuses for every session of this serving process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None
        self.in_process = 0  # settles the child could not do (each logged)

    def _pool(self) -> concurrent.futures.ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = concurrent.futures.ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_child_init,
                    initargs=(os.getpid(),),
                )
            return self._executor

    def start(self) -> None:
        """Start the child now (it imports Box2D and numpy once), not at the first settle."""
        self._pool().submit(int).result(TIMEOUT_S)

    def settle(
        self, bonus: EmpowermentBonus, env: TerrainSource, snaps: Sequence[Snapshot]
    ) -> list[float]:
        """``settle`` in the child; ``bonus`` ends in the state the same calls in-process leave
        it in (its RNG advanced past them)."""
        if not snaps:
            return []
        terrain = terrain_key(env)
        try:
            values, state = (
                self._pool().submit(settle, bonus, terrain, list(snaps)).result(TIMEOUT_S)
            )
        except Exception as e:  # a dead child (BrokenProcessPool), a timeout, a failure in it
            self._reset()
            self.in_process += 1
            log.warning(
                "bonus child process failed (%s: %s); this episode's bonuses are computed in "
                "the serving process", type(e).__name__, e,
            )  # fmt: skip
            return settle(bonus, terrain, snaps)[0]
        bonus.rng.bit_generator.state = state
        return values

    def _reset(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)
            for p in list((getattr(executor, "_processes", None) or {}).values()):
                if p.is_alive():  # a child stuck past TIMEOUT_S would hold a core
                    p.kill()

    def close(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
