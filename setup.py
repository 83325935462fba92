"""ament_python package flexsat_ros; also installs into a plain virtual environment with pip."""
import runpy
from glob import glob

from setuptools import find_packages, setup

package_name = 'flexsat_ros'
# The node list and executable names are stated once, in the interface module (plain Python, importable
# before install).
interface = runpy.run_path('flexsat_ros/interface.py')
NODES, EXECUTABLES = interface['NODES'], interface['EXECUTABLES']

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['tests', 'tests.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=['setuptools', 'numpy', 'scipy', 'numba', 'pyyaml', 'mcap', 'zstandard', 'hdrhistogram',
                      'pyarrow', 'tqdm', 'matplotlib'],   # pyarrow, tqdm, matplotlib: flexsat campaign
    extras_require={
        'plot': ['matplotlib'],
        'cluster': ['dask', 'distributed'],   # flexsat campaign run --scheduler
        'test': ['pytest', 'pytest-timeout', 'pytest-xdist', 'matplotlib', 'rosbags', 'mcap-ros2-support', 'dask',
                 'distributed'],
    },
    zip_safe=True,
    maintainer='flexsat_ros developers',
    maintainer_email='flexsat@example.com',
    description='SIL attitude control of an orbiting flexible spacecraft over ROS 2',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'flexsat = flexsat_ros.tools.cli:main',
            *(f'{EXECUTABLES[name]} = {module}:main' for name, module in NODES.items()),
        ],
    },
)
