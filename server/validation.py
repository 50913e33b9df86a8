"""Live validation updates of a :class:`~qoq.server.core.LiveScorer`: every stored pair keeps its
projected gradient and its two maxes (positive, negative set), so adding a validation trajectory is
one ``stored @ new.T`` and removing one searches the stored vectors against the index again -- no
gradient is recomputed (:mod:`qoq.indexer.live`). Both run under the scorer's state lock, rescore
the trajectory means and snapshot index + maxes together.

A call's deadline (``timeout``, seconds) is honoured up to the change: a call whose deadline passes
while it featurizes or waits for a lock raises TimeoutError and changes nothing. Once the index is
changed the update runs to its end (a half-applied update would leave the maxes of another set), so a
deadline that passes while the stored pairs are rescored (work that grows with the store) ends the
client's call DEADLINE_EXCEEDED although the change is made: a retry says so (an add: "already in the
set", a remove: "not in the set"), as do GetInfo's counts."""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

from qoq.indexer.errors import EmptyIndex, InvalidInput, NotFound, QoQError
from qoq.indexer.index import SETS
from qoq.indexer.trajectory import Trajectory

from .ids import check_id

if TYPE_CHECKING:
    from .core import LiveScorer


class _Deadline:
    def __init__(self, timeout: float | None) -> None:
        self.at = math.inf if timeout is None else time.monotonic() + timeout

    def left(self) -> float:
        """Seconds left (-1: no deadline, as ``Lock.acquire`` takes it); TimeoutError once passed."""
        if self.at == math.inf:
            return -1
        left = self.at - time.monotonic()
        if left <= 0:
            raise TimeoutError("deadline exceeded before the validation set changed (nothing changed)")
        return left

    @contextmanager
    def hold(self, lock: threading.Lock | threading.RLock) -> Iterator[None]:
        if not lock.acquire(timeout=self.left()):
            raise TimeoutError("deadline exceeded waiting for the scorer (nothing changed)")
        try:
            self.left()
            yield
        finally:
            lock.release()


_RETRIED = (" (an earlier call {did} it since the server started -- one that ended DEADLINE_EXCEEDED may have "
            "changed the set: the deadline is honoured until the set changes; rescoring the stored pairs after that "
            "runs to its end)")


class Changes:
    """Which validation ids this server's calls added or removed (the last of each, at most ``keep`` of them): a
    retry refused as "already in the set" / "not in the set" is told an earlier call did it -- and only then (every
    NOT_FOUND carried the hint, a typo'd id too)."""

    def __init__(self, keep: int = 1024) -> None:
        self.keep, self._last = keep, OrderedDict()

    def note(self, which: str, vid: str, what: str) -> None:
        self._last.pop((which, vid), None)
        self._last[(which, vid)] = what
        while len(self._last) > self.keep:
            self._last.popitem(last=False)

    def hint(self, which: str, vid: str, what: str) -> str:
        return _RETRIED.format(did=what) if self._last.get((which, vid)) == what else ""


@contextmanager
def _no_way_back(scorer: "LiveScorer", what: str) -> Iterator[threading.Event]:
    """A failure once the set has changed in memory (a full disk under the snapshot, memory running out)
    takes the scorer out of service: it went on scoring against a set its store did not hold, which a
    restart then lost, with the pairs scored meanwhile keeping maxes of that set; a retry was told "already
    in the set". A refusal before the change (set ``changed`` after it) is raised as it is."""
    changed = threading.Event()
    try:
        yield changed
    except BaseException as e:
        if not changed.is_set() and isinstance(e, QoQError):
            raise
        down = scorer.pairs.out_of_service(
            f"the server stopped scoring: {what} failed after the set changed in memory ({type(e).__name__}: {e}); "
            "restart it: it comes back with the validation set its store holds (GetInfo says which) and every "
            "acknowledged pair")
        if not isinstance(e, Exception):  # (KeyboardInterrupt, SystemExit: out of service, and on their way)
            raise
        raise down from e


def _check_new(scorer: "LiveScorer", vid: str, which: str) -> None:
    """Before featurizing: an id already in the set (index.add checks again under the lock)."""
    if which in SETS and scorer.engine.index.holds(vid, which):
        raise InvalidInput(f"trajectory {vid!r} is already in the {which} validation set"
                           f"{scorer.validation_changes.hint(which, vid, 'added')}")


def check_dims(scorer: "LiveScorer", trajectory: Trajectory) -> None:
    for name, want, got in (("obs", scorer.obs_dim, trajectory.obs.shape[1]),
                            ("action", scorer.action_dim, trajectory.action.shape[1])):
        if want is not None and got != want:
            raise InvalidInput(f"validation trajectory {trajectory.trajectory_id}: {name} has {got} values, "
                               f"the scored pairs {want}")


def add_validation(scorer: "LiveScorer", which: str, trajectory: Trajectory | None = None,
                   stored_id: str | None = None, validation_id: str | None = None,
                   timeout: float | None = None) -> tuple[str, int, int]:
    """Add a validation trajectory; stored scores are updated with one ``stored @ new.T`` (with an
    approximate IVF/HNSW index, that set's maxes are searched again, as a from-scratch rescoring would)."""
    deadline = _Deadline(timeout)
    scorer.pairs.check_in_service()
    if which not in SETS:
        raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
    if trajectory is not None:
        vid = validation_id or trajectory.trajectory_id
        check_id(vid, "validation_id" if validation_id else "trajectory_id")
        _check_new(scorer, vid, which)
        check_dims(scorer, trajectory)  # (before featurizing it)
        with deadline.hold(scorer.featurize_lock):
            f = scorer.engine.featurize([trajectory])
        vecs, norms = f.vectors, f.norms
    elif stored_id:
        vid = validation_id or stored_id
        if validation_id:
            check_id(validation_id, "validation_id")
        t = scorer.get(stored_id)  # (checks stored_id)
        _check_new(scorer, vid, which)
        with deadline.hold(scorer.pairs.lock):
            if t.discarded:  # (by a discard since the lookup)
                raise NotFound(f"trajectory {stored_id!r} was discarded")
            if not t.n:  # its pairs are queued, none stored yet
                raise NotFound(f"trajectory {stored_id!r} has no stored pairs yet")
            vecs = scorer.pairs.vectors_of(t)
        norms = None  # (the store keeps unit vectors alone: such a trajectory cannot serve mean influence)
    else:
        raise InvalidInput("AddValidation needs a trajectory or a stored trajectory id")
    with deadline.hold(scorer.pairs.lock):
        scorer.pairs.check_in_service()
        index = scorer.engine.index
        _check_new(scorer, vid, which)  # (again: a call racing this one, e.g. two retries, may have added it)
        if trajectory is not None:  # (again: a first pair may have recorded dims since the check above)
            scorer.adopt_dims(trajectory)
        scorer.pairs.ready_for_rescoring()
        flat = index.index_config.kind == "flat"
        # a flat set's new maxes need only the new vectors: computed before the set changes, so a read of the
        # stored vectors that fails (--vectors disk) refuses the call with nothing changed
        after = scorer.pairs.maxes_after_add(vecs, which) if flat else None
        with _no_way_back(scorer, f"adding {vid!r} to the {which} validation set") as changed:
            index.add(vecs, vid, which=which, norms=norms)
            changed.set()
            scorer.validation_changes.note(which, vid, "added")
            # an approximate search answers new pairs and a rescoring: the stored maxes must be its answers
            pos, neg = after if after is not None else scorer.pairs.maxes_recomputed(which)
            scorer.pairs.replace_maxes(pos, neg)
        return vid, len(vecs), scorer.pairs.n


def remove_validation(scorer: "LiveScorer", which: str, validation_id: str,
                      timeout: float | None = None) -> tuple[str, int, int]:
    """Remove a validation trajectory; that set's maxes are recomputed from the stored vectors."""
    deadline = _Deadline(timeout)
    if which not in SETS:
        raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
    if not validation_id:
        raise InvalidInput("validation_id must be non-empty")
    with deadline.hold(scorer.pairs.lock):
        scorer.pairs.check_in_service()
        index = scorer.engine.index
        if not index.holds(validation_id, which):
            check_id(validation_id, "validation_id")  # (one stored before ids were checked can still be removed)
            other = next(s for s in SETS if s != which)
            where = scorer.validation_changes.hint(which, validation_id, "removed")  # (first: a retry's answer)
            if index.holds(validation_id, other):
                where += f" (an entry of this id is in the {other} set)"
            raise NotFound(f"trajectory {validation_id!r} is not in the {which} validation set{where}")
        if which == "positive" and index.n_trajectories("positive") == 1:
            raise EmptyIndex("refusing to remove the last positive validation trajectory (scores need one)")
        scorer.pairs.ready_for_rescoring()
        after = None
        if index.index_config.kind == "flat":  # (a flat set is searched in a copy with the removal made, before
            trial = index.copy()               #  the set changes: a read of the stored vectors that fails
            trial.remove(validation_id, which)  #  (--vectors disk) refuses the call with nothing changed; an
            after = scorer.pairs.maxes_recomputed(which, trial)  # IVF/HNSW set, large, is not copied)
        with _no_way_back(scorer, f"removing {validation_id!r} from the {which} validation set") as changed:
            n_removed = index.remove(validation_id, which)
            changed.set()
            scorer.validation_changes.note(which, validation_id, "removed")
            pos, neg = after if after is not None else scorer.pairs.maxes_recomputed(which)
            scorer.pairs.replace_maxes(pos, neg)
        return validation_id, n_removed, scorer.pairs.n
