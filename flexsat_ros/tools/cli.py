"""The ``flexsat`` command: each subcommand maps onto one module.

    flexsat sim       offline closed loop (model/loop.py)
    flexsat sil       the node set as processes over ROS 2, recorded (sil.py)
    flexsat plant | controller | reference | record | replay | link   one node (nodes/)
    flexsat regress   controller regression against a bag (regress.py)
    flexsat report    summary and figure from a bag (report.py)
    flexsat margins   delay margins: predicted, simulated, over ROS (margins.py)

Bad input is one line on stderr naming what is wrong and the accepted range, with exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

import numpy as np

from .. import params
from ..interface import NODES
from .figure_path import PlotPathError

# `flexsat record` runs the recorder node; the other node commands carry the node's name.
NODE_COMMANDS = {('record' if name == 'recorder' else name): module for name, module in NODES.items()}


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


def _add_param_options(p: argparse.ArgumentParser) -> None:
    p.add_argument('--params-file', help='ROS 2 parameter file, e.g. config/A1.yaml')
    p.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE',
                   help='set one parameter (repeatable), as --ros-args -p does')


def _cmd_sim(a) -> int:
    from . import report
    from ..model import NonFiniteError, ValidityError
    from ..model.loop import check_memory, simulate

    a.plot = report.plot_path(a.plot)
    values = params.resolve(a.params_file, a.assignments)
    try:
        check_memory(values)
    except MemoryError as exc:
        raise UsageError(str(exc)) from None
    try:
        with np.errstate(over='ignore', invalid='ignore'):   # divergence is reported below, once
            result = simulate(values)
    except (NonFiniteError, ValidityError) as exc:
        raise UsageError(f'simulation stopped: {exc}') from None
    tr = report.from_loop(result)
    m = report.metrics(tr)
    case = params.case_name(a.params_file)
    if a.plot:
        report.plot(tr, a.plot, title=f'flexsat sim {case}', case=case)
    if a.json:
        print(json.dumps({'case': case, **m, **({'plot': a.plot} if a.plot else {})}))
    else:
        print(f'flexsat sim: case {case}, N = {values["num_modes"]}, {values["rate_hz"]:g} Hz, '
              f'{m["final_time"]:g} s')
        print(report.summary_text(m, case))
        if a.plot:
            print(f'figure: {a.plot}')
    return 0


def _cmd_params(a) -> int:
    print(params.markdown_table())
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``flexsat`` parser; of the EXTRA_COMMANDS only ``command``'s module is imported for its
    options (None: every one), so a command starts without loading what the others need."""
    ap = argparse.ArgumentParser(prog='flexsat', description=__doc__.split('\n')[0])
    sub = ap.add_subparsers(dest='command', required=True, metavar='COMMAND')

    p = sub.add_parser('sim', help='run the offline closed loop and print its summary')
    _add_param_options(p)
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plot', metavar='FILE.png', help='write the paper-style figure; an existing file is kept '
                   'and the next free name (FILE-2.png, ...) is written and printed')
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser('params', help='print the parameter table (Markdown)')
    p.set_defaults(func=_cmd_params)

    for name, module in NODE_COMMANDS.items():
        sub.add_parser(name, help=f'run the {name} node (arguments go to the node: --ros-args ...)')
    for name, module, help_text in EXTRA_COMMANDS:
        p = sub.add_parser(name, help=help_text)
        if command in (None, name):
            module = importlib.import_module(module)
            module.add_arguments(p)
            p.set_defaults(func=module.run)
    return ap


# Subcommands whose options live with their module: (name, module, help).
EXTRA_COMMANDS: list[tuple[str, str, str]] = [
    ('sil', 'flexsat_ros.tools.sil', 'fly a run over ROS 2: node processes, recorded to a bag'),
    ('regress', 'flexsat_ros.tools.regress', 'drive a fresh controller with a recorded run, compare torques'),
    ('report', 'flexsat_ros.tools.report', 'summary and paper-style figure of a recorded run (bag)'),
    ('margins', 'flexsat_ros.tools.margins', 'torque delay the loop tolerates: predicted, simulated, over ROS'),
    ('bag', 'flexsat_ros.bag.recover', 'bag tools: recover (finish an unfinished bag for every reader)'),
    ('campaign', 'flexsat_ros.tools.campaign.command', 'dispersion campaigns: run, rerun one case, report'),
]


def _ros_missing(exc: ModuleNotFoundError) -> bool:
    """A ROS 2 Python package is what is missing (rclpy, a message package)."""
    root = (exc.name or '').split('.')[0]
    return root in ('rclpy', 'rosidl_runtime_py', 'rpyutils') or root.endswith(('_msgs', '_interfaces', '_srvs'))


ROS_MISSING = ('{} is not installed: this command needs ROS 2 Jazzy\'s Python packages '
               '(pip install "ros-jazzy-rclpy[fastrtps]" ros-jazzy-common-interfaces, or source a ROS install)')


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = argv[0] if argv else None
    try:
        if command in NODE_COMMANDS:
            module = importlib.import_module(NODE_COMMANDS[command])
            return module.main(args=[f'flexsat {command}', *argv[1:]]) or 0
        a = build_parser(command).parse_args(argv)
        return a.func(a)
    except (params.ParameterError, UsageError, PlotPathError) as exc:
        print(f'flexsat {command}: error: {exc}', file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if not _ros_missing(exc):
            raise
        print(f'flexsat {command}: error: ' + ROS_MISSING.format(exc.name.split('.')[0]), file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
