"""Declare a node's parameters from the table in flexsat_ros.params, and validate every change.

Descriptors carry the description, the accepted range and read-only where the table says so; the
on-set callback rejects a bad value with the table's reason and leaves the running value untouched.
"""
from __future__ import annotations

import sys

from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from .. import params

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
    # Integer ranges go into the descriptor too (closed, as ROS ranges are); a float range would make
    # rclpy reject a value with its own message before the table's check names the accepted range, so
    # floats carry theirs in additional_constraints only.
    if p.kind == 'int' and p.low is not None and p.high is not None:
        d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    return d


def declare(node, node_name: str) -> dict:
    """Declare the table's parameters of ``node_name`` on ``node``; return their validated values.

    Raises StartupParameterError naming the parameter if an override (-p, params file) is invalid.
    """
    table = [p for p in params.TABLE if p.node == node_name]
    node.add_on_set_parameters_callback(lambda changes: validate(changes))
    values = {}
    for p in table:
        try:
            param = node.declare_parameter(p.name, p.default, descriptor(p))
        except Exception as exc:  # rclpy raises several types for a bad override; report them alike
            raise StartupParameterError(f'{p.name}: {exc}') from None
        values[p.name] = _value(param)
    return values


def _value(param: Parameter):
    v = param.value
    return [float(x) for x in v] if param.type_ == Parameter.Type.DOUBLE_ARRAY else v


def validate(changes: list[Parameter]) -> SetParametersResult:
    """The on-set callback: every change of a table parameter must pass the table's check."""
    for param in changes:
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
    """Nodes other than the plant follow /clock unless told otherwise (-p use_sim_time:=false)."""
    if 'use_sim_time' not in node._parameter_overrides:
        node.set_parameters([Parameter('use_sim_time', value=True)])


def wants_help(args=None) -> bool:
    """True if -h or --help comes before any --ros-args (``args`` as rclpy takes them: argv[0] first)."""
    argv = list(sys.argv if args is None else args)[1:]
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '-h' in argv or '--help' in argv


def usage(node_name: str) -> str:
    """The --help text of a loop node: how to start it and its parameters from the table."""
    lines = [f'usage: {node_name} [-h] [--ros-args [-p NAME:=VALUE]... [--params-file FILE] '
             '[-r __ns:=/NAMESPACE] [-r __node:=NAME]]',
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
