"""Loss accounting of one recorded topic from its publishers' sequence numbers."""
from __future__ import annotations


class Loss:
    """One topic: messages its publishers numbered while we listened, against those we got."""

    def __init__(self):
        self.streams: list[list[int]] = []   # [first, last] sequence number, per publisher
        self.recorded = 0
        self.unnumbered = 0                  # messages without a sequence number (rmw gave none)
        self.middleware_lost = 0             # what the message_lost event reported

    def add(self, seq: int | None, publishers: int) -> None:
        self.recorded += 1
        if not seq:
            self.unnumbered += 1
            return
        for s in self.streams:
            if s[1] == seq - 1:
                s[1] = seq
                return
        behind = [s for s in self.streams if s[1] < seq]
        if behind and len(self.streams) >= publishers:   # no unseen publisher: a gap
            max(behind, key=lambda s: s[1])[1] = seq
        else:
            self.streams.append([seq, seq])

    def stats(self) -> dict:
        published = sum(last - first + 1 for first, last in self.streams) + self.unnumbered
        out = {'published': None if self.unnumbered else published, 'recorded': self.recorded,
               'lost': max(published - self.recorded, self.middleware_lost), 'publishers': len(self.streams),
               'before_subscribed': sum(first - 1 for first, _ in self.streams)}
        return out
