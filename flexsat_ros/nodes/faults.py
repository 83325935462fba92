"""Faults of a node, counted per reason and logged once per burst: never silent, never a flood."""
from __future__ import annotations


class Faults:
    """Count each fault by reason; log the first of a burst as a warning and the burst's size at its end."""

    def __init__(self, logger):
        self._logger = logger
        self.counts: dict[str, int] = {}
        self._bursts: dict[str, int] = {}

    def report(self, reason: str, text: str, count: int = 1) -> None:
        """``count`` faults of ``reason`` at once (one burst entry)."""
        self.counts[reason] = self.counts.get(reason, 0) + count
        n = self._bursts.get(reason, 0) + 1
        self._bursts[reason] = n
        if n == 1:
            self._logger.warning(f'{text} [{reason}; further ones counted, logged when the burst ends]')

    def clear(self, reason: str) -> None:
        n = self._bursts.pop(reason, 0)
        if n > 1:
            self._logger.warning(f'{reason}: burst of {n} ended')

    def values(self) -> dict[str, int]:
        """The counts as diagnostics key/values (fault.<reason>)."""
        return {f'fault.{k}': v for k, v in sorted(self.counts.items())}
