"""The scoring queue: one FIFO per trajectory, micro-batches taken round-robin across them.

With one shared FIFO a station pipelining thousands of pairs put every other station's next pair behind all
of them (and, once it held the whole queue, had them refused). Here a batch takes one pair of each waiting
trajectory in turn (each trajectory's pairs stay in step order), so a pair waits behind at most about one
micro-batch whatever another stream queued; and no trajectory may hold more than the room left beside it
(:meth:`FairQueue.refusal`), so a flood is refused before the stations beside it are. ``take``'s cap per
trajectory (``per_key``) keeps micro-batches short while other streams are about: a pair also waits for the
batch being featurized when it arrives, and a flood's full batches made that wait long.

Not thread-safe: the scorer holds its ``_qlock`` around every call."""
from __future__ import annotations

from collections import OrderedDict, deque
from typing import Generic, TypeVar

T = TypeVar("T")


class FairQueue(Generic[T]):
    """Items queued per trajectory id."""

    def __init__(self) -> None:
        self._fifos: OrderedDict[str, deque[T]] = OrderedDict()  # in turn order: the next to serve first
        self._n = 0
        self.last_keys = 0  # how many keys the last take took items of

    def __len__(self) -> int:
        return self._n

    def held(self, key: str) -> int:
        """How many of the queued items are ``key``'s."""
        q = self._fifos.get(key)
        return len(q) if q else 0

    def append(self, key: str, item: T) -> None:
        q = self._fifos.get(key)
        if q is None:  # (a key with nothing queued waits for its turn at the end of the round)
            q = self._fifos[key] = deque()
        q.append(item)
        self._n += 1

    @property
    def n_keys(self) -> int:
        """How many trajectories have items queued."""
        return len(self._fifos)

    def take(self, n: int, per_key: int | None = None) -> list[T]:
        """Up to ``n`` items, one per key in turn, at most ``per_key`` of any one key (None: no cap); a key
        served goes to the end of the round."""
        out: list[T] = []
        fifos = self._fifos
        capped: list[tuple[str, deque[T]]] = []  # (out of this batch; back in turn order after it)
        got: dict[str, int] = {}
        while len(out) < n and fifos:
            key, q = next(iter(fifos.items()))
            out.append(q.popleft())
            got[key] = c = got.get(key, 0) + 1
            if not q:
                del fifos[key]
            elif per_key is not None and c >= per_key:
                capped.append((key, fifos.pop(key)))
            else:
                fifos.move_to_end(key)
        for key, q in capped:
            fifos[key] = q
        self._n -= len(out)
        self.last_keys = len(got)
        return out

    def refusal(self, adds: dict[str, int], capacity: int) -> str | None:
        """Why adding ``adds`` (items per trajectory) is refused now, or None: the queue would overfill, or a
        trajectory would hold more than the room then left (so there is always room beside the largest
        holder for a station that has nothing queued: a trajectory alone may fill half the queue)."""
        total = sum(adds.values())
        after = self._n + total
        if after > capacity:
            return f"scoring queue full ({self._n}/{capacity} pairs)"
        room = capacity - after
        for k, m in adds.items():
            mine = self.held(k) + m
            if mine > 1 and mine > room:
                return (f"trajectory {k} would hold {mine} of the {after} queued pairs, more than the {room} "
                        f"then left for other streams ({capacity} in all)")
        return None

    @staticmethod
    def never_fits(adds: dict[str, int], capacity: int) -> bool:
        """Whether ``adds`` would be refused even by an empty queue (no retry can help: split the call)."""
        return FairQueue().refusal(adds, capacity) is not None
