"""ament_python package setup for magcla_ros."""
import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'magcla_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # graph.yaml and the rest; foxglove_layout.json, the Foxglove app's layout.
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        # The hand's meshes (/hand/markers names them package://magcla_ros/meshes/hand/...).
        ('share/' + package_name + '/meshes/hand', glob('meshes/hand/*')),
        # The shipped policies (models/<name>/*): installed, agent_node and the launchers find
        # them in share/magcla_ros/models (magcla_ros/core/files/shipped.py).
        *[('share/' + package_name + '/' + folder, glob(folder + '/*'))
          for folder in sorted(glob('models/*')) if os.path.isdir(folder)],
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='magcla_ros developers',
    maintainer_email='magcla@example.com',
    description='MAGCLA+SHER multi-agent in-hand manipulation as a ROS 2 node graph.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_node = magcla_ros.nodes.sim_node:main',
            'agent_node = magcla_ros.nodes.agent_node:main',
            'fault_node = magcla_ros.nodes.fault_node:main',
            'recorder_node = magcla_ros.nodes.recorder_node:main',
            'camera_node = magcla_ros.nodes.camera_node:main',
            'foxglove_node = magcla_ros.nodes.foxglove_node:main',
            'magcla = magcla_ros.cli:main',
        ],
    },
)
