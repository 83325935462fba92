"""Fault logging for the nodes: once per burst, never silent, never a flood."""
from __future__ import annotations


class BurstLog:
    """Log the first fault of a burst as a warning, and the burst's size when it ends."""

    def __init__(self, logger):
        self._logger = logger
        self._bursts: dict[str, int] = {}

    def report(self, key: str, text: str) -> None:
        n = self._bursts.get(key, 0) + 1
        self._bursts[key] = n
        if n == 1:
            self._logger.warning(text + ' (further ones counted, logged when the burst ends)')

    def clear(self, key: str) -> None:
        n = self._bursts.pop(key, 0)
        if n > 1:
            self._logger.warning(f'{key}: burst of {n} ended')
