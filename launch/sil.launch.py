"""Launch the SIL node set: the recorder and the loop nodes, with the arguments `flexsat sil` gives them.

    ros2 launch flexsat_ros sil.launch.py [params_file:=FILE] [bag:=DIR] [clock_mode:=lockstep|realtime]

The run's parameters are resolved as `flexsat sil` resolves them (table defaults, the params file,
then clock_mode if given), checked, and written to one run file that every node reads and the
recorder embeds in the bag. The node list comes from flexsat_ros.interface and each node's arguments
from flexsat_ros.tools.sil.node_arguments, so this file and `flexsat sil` start the same processes.
When the plant has flown its duration the launch shuts down, and the recorder finalizes the bag; the
run file's temporary directory is removed at shutdown (OnShutdown: every node read it at its start).
Included in a namespace (a GroupAction with PushRosNamespace('sat1')) the parameters still apply,
the run file's sections being '/**/node'; with more than one spacecraft on a domain, add
SetRemap(src='/clock', dst='clock') there too, so each set keeps its own sim clock (/sat1/clock).

Exit status (what LaunchService.run returns and `ros2 launch` exits with): 0 when the plant exited 0
before the launch shut down (it flew its duration; a plant stopped by a signal of its own also exits 0,
"run interrupted"); 1 when the plant exited non-zero (a failed or unhealthy run: the reasons are in its
log and on /diagnostics, e.g. the controller stopped answering), when the launch shut down before the
plant exited (Ctrl-C), or on any other error in the launch (e.g. a bad params file). Launch itself only
logs a process's exit status: run() returns 1 after an exception raised in launch, else 0. So a failed
run raises RunFailed, in the handler of a RunFailure event of its own (raised in a handler of the plant's
exit, it would skip the handlers after that one, launch's own among them). It is 1 whatever the plant's.
"""
import os
import shutil
import tempfile

from flexsat_ros import interface, params
from flexsat_ros.tools import sil

PACKAGE = 'flexsat_ros'
#: launch argument -> description; defaults are set in generate_launch_description
ARGUMENTS = {
    'params_file': 'ROS 2 parameter file of the run (default: the installed config/A1.yaml)',
    'bag': 'bag directory to create (default: bags/<case>_<date>-<time>)',
    'clock_mode': 'lockstep or realtime (default: what the params file says)',
}
FINISHED = 'plant finished the run'


class RunFailed(Exception):
    """Raised in the launch so that LaunchService.run returns 1."""


def plan(params_file: str, bag: str = '', clock_mode: str = '') -> tuple[str, dict[str, list[str]]]:
    """The run directory (new, holding the run file; the caller removes it) and node -> arguments of each
    process of the run, in start order (recorder first).

    Raises params.ParameterError for a bad params file or clock_mode, before making anything.
    """
    values = params.resolve(params_file or None, [f'clock_mode:={clock_mode}'] if clock_mode else [])
    case = params.case_name(params_file)
    run_dir = tempfile.mkdtemp(prefix='flexsat_launch_')
    run_file = os.path.join(run_dir, 'run_params.yaml')
    with open(run_file, 'w') as f:
        f.write(sil.params_yaml(values))
    return run_dir, sil.node_arguments(run_file, bag_dir=bag or sil.default_bag_dir(case), case=case)


def plant_failure(returncode: int, shutting_down: bool) -> str | None:
    """Why the run failed, from the plant's exit status and whether the launch was shutting down already
    (Ctrl-C, an error) when the plant exited; None: the plant flew its duration and exited 0."""
    if returncode != 0:
        return f'plant exited with status {returncode}: the run failed or is unhealthy (reasons in its log)'
    if shutting_down:
        return 'the launch shut down (Ctrl-C or an error) before the plant finished the run'
    return None


def generate_launch_description():
    from ament_index_python.packages import get_package_share_directory
    from launch import Event, EventHandler, LaunchDescription
    from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
    from launch.event_handlers import OnProcessExit, OnShutdown
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    class RunFailure(Event):
        """The run failed, for ``reason``: its handler raises RunFailed."""
        name = 'flexsat_ros.RunFailure'

        def __init__(self, reason: str):
            super().__init__()
            self.reason = reason

    def fail(context):
        raise RunFailed(context.locals.event.reason)

    defaults = {'params_file': os.path.join(get_package_share_directory(PACKAGE), 'config', 'A1.yaml'),
                'bag': '', 'clock_mode': ''}

    def processes(context):
        given = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
        run_dir, nodes = plan(**given)

        def on_plant_exit(event, context):
            reason = plant_failure(event.returncode, context.is_shutdown)
            return EmitEvent(event=RunFailure(reason) if reason else Shutdown(reason=FINISHED))

        actions = [RegisterEventHandler(OnShutdown(
            on_shutdown=lambda event, context: shutil.rmtree(run_dir, ignore_errors=True)))]
        for node, arguments in nodes.items():
            process = Node(package=PACKAGE, executable=interface.EXECUTABLES[node], arguments=arguments,
                           output='screen')
            actions.append(process)
            if node == 'plant':
                actions.append(RegisterEventHandler(OnProcessExit(target_action=process, on_exit=on_plant_exit)))
        return actions

    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=defaults[name], description=text)
          for name, text in ARGUMENTS.items()),
        RegisterEventHandler(EventHandler(matcher=lambda event: isinstance(event, RunFailure),
                                          entities=[OpaqueFunction(function=fail)])),
        OpaqueFunction(function=processes),
    ])
