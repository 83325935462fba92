"""Declare a node's parameters from the table in flexsat_ros.params, and validate every change.

Descriptors carry the description, the accepted range (integer_range or floating_point_range, what
`ros2 param describe` and rqt show) and read-only where the table says so; the on-set callback rejects a
bad value with the table's reason and leaves the running value untouched.

rclpy applies a descriptor's range before any on-set callback, in its own words and with closed bounds
(NaN and infinities fail it too). So a pre-set callback hands rclpy the running value in place of a change
the table refuses, carrying the table's reason, and the on-set callback rejects it with that reason.
Declaration calls no pre-set callback: a parameter is declared with a bare descriptor (the on-set callback
judges a start-up override) and then given its full one.
"""
from __future__ import annotations

import math
import sys

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from .. import interface, params

_TYPES = {
    'float': ParameterType.PARAMETER_DOUBLE,
    'int': ParameterType.PARAMETER_INTEGER,
    'bool': ParameterType.PARAMETER_BOOL,
    'str': ParameterType.PARAMETER_STRING,
    'float[3]': ParameterType.PARAMETER_DOUBLE_ARRAY,
}


class StartupParameterError(Exception):
    """A node started with a parameter value outside its range."""


def descriptor(p: params.Param) -> ParameterDescriptor:
    d = ParameterDescriptor(
        name=p.name, type=_TYPES[p.kind],
        description=f'{p.description} [{p.unit}] (paper: {p.symbol})',
        additional_constraints=f'accepted: {p.range_text()}' + ('' if p.live else '; read-only while running'),
        read_only=not p.live)
    # ROS ranges are closed: an open bound shows as its end point, and the table's check refuses it.
    if p.kind == 'int' and p.low is not None and p.high is not None:
        d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    elif p.kind in ('float', 'float[3]') and (p.low is not None or p.high is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if p.low is None else float(p.low),
            to_value=math.inf if p.high is None else float(p.high), step=0.0)]
    return d


class _Refused(Parameter):
    """The running value standing in for a change the table refuses, with the table's reason."""

    def __init__(self, running: Parameter, reason: str):
        super().__init__(running.name, running.type_, running.value)
        self.reason = reason


def declare(node, node_name: str) -> dict:
    """Declare the table's parameters of ``node_name`` on ``node``; return their validated values.

    Raises StartupParameterError naming the parameter if an override (-p, params file) is invalid.
    """
    table = {p.name: p for p in params.TABLE if p.node == node_name}
    node.add_pre_set_parameters_callback(lambda changes: [_stand_in(node, table, c) for c in changes])
    node.add_on_set_parameters_callback(validate)
    values = {}
    for p in table.values():
        try:
            param = node.declare_parameter(p.name, p.default)
        except Exception as exc:  # rclpy raises several types for a bad override; report them alike
            raise StartupParameterError(f'{p.name}: {exc}') from None
        node.set_descriptor(p.name, descriptor(p))
        values[p.name] = _value(param)
    return values


def _stand_in(node, table: dict, change: Parameter) -> Parameter:
    """The pre-set callback, per change: a table parameter of its declared type that the table refuses
    becomes a _Refused stand-in (a wrong type is left to rclpy, which names it)."""
    p = table.get(change.name)
    if p is None or change.type_.value != _TYPES[p.kind]:
        return change
    try:
        p.check(_value(change))
    except params.ParameterError as exc:
        return _Refused(node.get_parameter(change.name), str(exc))
    return change


def _value(param: Parameter):
    v = param.value
    return [float(x) for x in v] if param.type_ == Parameter.Type.DOUBLE_ARRAY else v


def validate(changes: list[Parameter]) -> SetParametersResult:
    """The on-set callback: every change of a table parameter must pass the table's check."""
    for param in changes:
        if isinstance(param, _Refused):
            return SetParametersResult(successful=False, reason=param.reason)
        if param.name not in params.BY_NAME:
            continue
        try:
            params.check(param.name, _value(param))
        except params.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
    return SetParametersResult(successful=True)


def changed_values(changes: list[Parameter]) -> dict:
    """The table parameters among ``changes``, as plain values (for post-set callbacks)."""
    return {p.name: _value(p) for p in changes if p.name in params.BY_NAME}


def use_sim_time_by_default(node) -> None:
    """The link follows /clock unless told otherwise (-p use_sim_time:=false). The controller and the
    reference step on the stamps of what they take, not on the ROS clock, so they keep the system clock:
    a time source's /clock subscription cost each of them about 60 us of CPU per cycle (bench/sil_loop.py);
    -p use_sim_time:=true still gives them sim-time log stamps."""
    if 'use_sim_time' not in node._parameter_overrides:
        node.set_parameters([Parameter('use_sim_time', value=True)])


def wants_help(args=None) -> bool:
    """True if -h or --help comes before any --ros-args (``args`` as rclpy takes them: argv[0] first)."""
    argv = list(sys.argv if args is None else args)[1:]
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '-h' in argv or '--help' in argv


def usage(node_name: str) -> str:
    """The --help text of a loop node or the link: how to start it and its parameters from the table."""
    lines = [f'usage: {interface.EXECUTABLES[node_name]} [-h] [--ros-args [-p NAME:=VALUE]... '
             '[--params-file FILE] [-r __ns:=/NAMESPACE] [-r __node:=NAME]]',
             '',
             f'The flexsat_ros {node_name} node (ROS 2). Its parameters are set at start with',
             f'--ros-args -p NAME:=VALUE or a params file ("/**/{node_name}:" section, any namespace),',
             f'the live ones also while it runs (ros2 param set /{node_name} NAME VALUE):',
             '']
    table = [p for p in params.TABLE if p.node == node_name]
    width = max((len(p.name) for p in table), default=0)
    for p in table:
        default = str(p.default).lower() if isinstance(p.default, bool) else p.default
        unit = '' if p.unit == '-' else f' [{p.unit}]'
        lines.append(f'  {p.name:<{width}}  {p.description}{unit}')
        symbol = '' if p.symbol == '-' else f'; paper: {p.symbol}'
        lines.append(f'  {"":<{width}}  default {default}; accepted: {p.range_text()}; '
                     f'{"live" if p.live else "read-only while running"}{symbol}')
    lines += ['', 'options:', '  -h, --help  show this help and exit (before --ros-args)',
              '  --ros-args  ROS arguments: -p NAME:=VALUE, --params-file FILE, -r FROM:=TO, '
              '--log-level LEVEL']
    return '\n'.join(lines)
