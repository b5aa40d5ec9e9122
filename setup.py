"""Packaging of wirebonder_ff (ament_python)."""

from glob import glob
import os

from setuptools import find_packages
from setuptools import setup

package_name = 'wirebonder_ff'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'), glob('config/*.yaml')),
        (os.path.join('share', package_name, 'launch'), glob('launch/*.launch.py')),
    ],
    # The ROS 2 Python packages (rclpy, messages) come from the ROS install or, on a
    # machine without one, from requirements.txt; never require them here.
    install_requires=['setuptools', 'numpy', 'scipy', 'matplotlib', 'PyYAML', 'rosbags'],
    zip_safe=True,
    maintainer='wirebonder_ff maintainers',
    maintainer_email='maintainer@wirebonder-ff.org',
    description='Feedforward learning (NOILC, Wiener fit, ILC-BF) for a wirebonder x-stage.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'plant_simulator = wirebonder_ff.nodes.plant_simulator:main',
            'controller = wirebonder_ff.nodes.controller:main',
            'ilc_learner = wirebonder_ff.nodes.ilc_learner:main',
            'bringup = wirebonder_ff.nodes.bringup:main',
            'reproduce = wirebonder_ff.reproduce:main',
            'benchmarks = wirebonder_ff.benchmarks:main',
            'learn = wirebonder_ff.learn:main',
        ],
    },
)
