"""How many damaged samples a run may skip before it stops (the trainer's bad-data policy).

Loader workers skip damaged data and send the records back inside the batches
(``batch["skipped"]``, see :mod:`train_geometry.data`); :class:`BadSampleBudget` adds them up
in the main process, logs each damaged shard / sample once (shard and key), and raises
:class:`TooManyBadSamples` when the samples lost exceed

    ``max(max_bad_samples, max_bad_fraction * samples read)``

so a few bad samples in a long run are survived, while a run whose data is mostly damaged
stops early with the reason. ``max_bad_samples=0, max_bad_fraction=0`` stops at the first one.
"""

from __future__ import annotations

import logging
from typing import Any, Dict, Iterable, List, Optional

__all__ = ["BadSampleBudget", "TooManyBadSamples", "describe"]

log = logging.getLogger(__name__)


class TooManyBadSamples(ValueError):
    """More damaged samples than the budget allows (the message says how many and where)."""


def describe(record: Dict[str, Any]) -> str:
    """One line for a skip record: ``SHARD: sample KEY: reason (N samples lost)``."""
    where = record["shard"] + (f": sample {record['key']}" if record.get("key") else "")
    lost = record.get("lost")
    return f"{where}: {record['reason']}" + (f" ({lost} samples lost)" if lost and lost > 1
                                             else "")


class BadSampleBudget:
    """Counts damaged samples against ``max(max_count, max_fraction * samples read)``.

    Parameters
    ----------
    max_count : int
        Samples that may always be lost (>= 0).
    max_fraction : float
        Share of the samples read (good + lost) that may be lost, in [0, 1].
    count, seen : int
        Starting counts (a resumed run continues its totals).
    """

    def __init__(self, max_count: int = 100, max_fraction: float = 0.01, count: int = 0,
                 seen: int = 0):
        if int(max_count) < 0:
            raise ValueError(f"max_bad_samples must be >= 0, got {max_count}")
        if not 0.0 <= float(max_fraction) <= 1.0:
            raise ValueError(f"max_bad_fraction must be in [0, 1], got {max_fraction}")
        self.max_count, self.max_fraction = int(max_count), float(max_fraction)
        self.count, self.seen = int(count), int(seen)
        self.examples: List[str] = []
        self._logged = set()

    def allowed(self) -> float:
        return max(self.max_count, self.max_fraction * (self.seen + self.count))

    def add(self, records: Optional[Iterable[Dict[str, Any]]], good: int,
            what: str = "train") -> None:
        """Add one batch: its ``skipped`` records and its number of good samples."""
        self.seen += int(good)
        last = None
        for r in records or ():
            lost = r.get("lost")
            self.count += 1 if lost is None else int(lost)
            line = describe(r)
            last = line
            sig = (r["shard"], r.get("key"), r["reason"])
            if sig in self._logged:       # a resampled shard comes round again: log it once
                log.debug("skipped %s data again: %s", what, line)
                continue
            self._logged.add(sig)
            if len(self.examples) < 20:
                self.examples.append(line)
            log.warning("skipped damaged %s data: %s [%d lost so far of %d read]", what,
                            line, self.count, self.seen + self.count)
        if last is not None and self.count > self.allowed():
            raise TooManyBadSamples(
                f"stopping: {self.count} damaged samples lost of {self.seen + self.count} read "
                f"is more than max(max_bad_samples={self.max_count}, max_bad_fraction="
                f"{self.max_fraction:g} x read) allows; last: {last} (check the data with "
                "`thickgen verify`)")
