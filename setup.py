# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Setup script of liteloc_ros (an ament_python package; also `pip install -e .`)."""

from glob import glob

from setuptools import find_packages
from setuptools import setup

package_name = 'liteloc_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         sorted(glob('config/*.yaml') + glob('config/*.xml') + glob('config/*.rviz'))),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    python_requires='>=3.10',
    maintainer='The liteloc_ros Authors',
    maintainer_email='liteloc@example.com',
    description='LiteLoc visual localization on a colour-free 3D Gaussian feature map (ROS 2).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'localizer = liteloc_ros.ros.node:main',
            'liteloc-map = liteloc_ros.mapping.pipeline:cli',
            'liteloc-eval = liteloc_ros.localization.evaluate:cli',
            'liteloc-bag = liteloc_ros.ros.bag:main',
            'liteloc-demo = liteloc_ros.ros.demo:main',
        ],
    },
)
