"""A node's status on /diagnostics: one DiagnosticStatus named after the node, stamped in sim time."""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType

from .. import interface as m

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
STATUS_PERIOD = 1.0                  # s of wall time: the status goes on when sim time stands still
WALL_CLOCK = Clock(clock_type=ClockType.STEADY_TIME)


class StatusPublisher:
    def __init__(self, node, name: str):
        self._name = name
        self._pub = node.create_publisher(DiagnosticArray, m.DIAGNOSTICS.name, m.DIAGNOSTICS_QOS_DEPTH)

    @property
    def publisher(self):
        return self._pub

    def publish(self, t_ns: int, level: int, message: str, values: dict) -> None:
        status = DiagnosticStatus(level=level, name=self._name, message=message, hardware_id='sil',
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        m.set_stamp(msg.header.stamp, t_ns)
        self._pub.publish(msg)


    def report(self, t_ns: int, message: str, values: dict, faults, errors=()) -> None:
        """A node's status: its values, its fault counts, healthy and the reasons if not."""
        values = dict(values, **faults.values(), healthy=not errors)
        if errors:
            values['reasons'] = '; '.join(errors)
        self.publish(t_ns, level_of(faults.counts, errors), message, values)


def summary(head: str, values: dict) -> str:
    """The one final log line of a node: 'head: key=value, ...'."""
    return f'{head}: ' + ', '.join(f'{k}={v}' for k, v in values.items())


def level_of(faults: dict, errors: list) -> int:
    """ERROR with a reason to stop trusting the run, WARN with faults counted, else OK."""
    return ERROR if errors else (WARN if faults else OK)
