"""Launch the SIL node set: the recorder and the loop nodes, with the arguments `flexsat sil` gives them.

    ros2 launch flexsat_ros sil.launch.py [params_file:=FILE] [bag:=DIR] [clock_mode:=lockstep|realtime]

The run's parameters are resolved as `flexsat sil` resolves them (table defaults, the params file,
then clock_mode if given), checked, and written to one run file that every node reads and the
recorder embeds in the bag. The node list comes from flexsat_ros.interface and each node's arguments
from flexsat_ros.tools.sil.node_arguments, so this file and `flexsat sil` start the same processes.
When the plant has flown its duration the launch shuts down, and the recorder finalizes the bag.
Included in a namespace (a GroupAction with PushRosNamespace('sat1')) the parameters still apply,
the run file's sections being '/**/node'; with more than one spacecraft on a domain, add
SetRemap(src='/clock', dst='clock') there too, so each set keeps its own sim clock (/sat1/clock).
"""
import os
import tempfile

from flexsat_ros import params
from flexsat_ros.tools import sil

PACKAGE = 'flexsat_ros'
#: launch argument -> description; defaults are set in generate_launch_description
ARGUMENTS = {
    'params_file': 'ROS 2 parameter file of the run (default: the installed config/A1.yaml)',
    'bag': 'bag directory to create (default: bags/<case>_<date>-<time>)',
    'clock_mode': 'lockstep or realtime (default: what the params file says)',
}


def plan(params_file: str, bag: str = '', clock_mode: str = '') -> dict[str, list[str]]:
    """Executable -> arguments of each process of the run, in start order (recorder first).

    Raises params.ParameterError for a bad params file or clock_mode.
    """
    values = params.resolve(params_file or None, [f'clock_mode:={clock_mode}'] if clock_mode else [])
    case = params.case_name(params_file)
    run_file = os.path.join(tempfile.mkdtemp(prefix='flexsat_launch_'), 'run_params.yaml')
    with open(run_file, 'w') as f:
        f.write(sil.params_yaml(values))
    return sil.node_arguments(run_file, bag_dir=bag or sil.default_bag_dir(case), case=case)


def generate_launch_description():
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    defaults = {'params_file': os.path.join(get_package_share_directory(PACKAGE), 'config', 'A1.yaml'),
                'bag': '', 'clock_mode': ''}

    def processes(context):
        given = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
        actions, plant = [], None
        for executable, arguments in plan(**given).items():
            node = Node(package=PACKAGE, executable=executable, arguments=arguments, output='screen')
            actions.append(node)
            plant = node if executable == 'plant' else plant
        actions.append(RegisterEventHandler(OnProcessExit(
            target_action=plant, on_exit=[EmitEvent(event=Shutdown(reason='plant finished the run'))])))
        return actions

    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=defaults[name], description=text)
          for name, text in ARGUMENTS.items()),
        OpaqueFunction(function=processes),
    ])
