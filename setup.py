"""ament_python set-up for ctrl_world_ros."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'ctrl_world_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={package_name: ['robot/urdf/*.urdf', 'robot/assets/*',
                                 'model/assets/*.mcap', 'model/assets/*/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/msg_docs', glob('msg_docs/*.md')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.26',
        'scipy>=1.11',
        'torch>=2.4',
        'pytorch-kinematics>=0.7',
        'safetensors>=0.4',
        'tqdm>=4.60',
        'PyYAML>=6.0',
    ],
    zip_safe=False,
    maintainer='ctrl_world_ros maintainers',
    maintainer_email='maintainers@ctrl-world-ros.invalid',
    description='Ctrl-World video world model as a virtual DROID robot for ROS 2.',
    license='Apache-2.0',
    extras_require={'test': ['pytest'], 'sim': ['mujoco>=3.1']},
    entry_points={
        'console_scripts': [
            'ctrl-world = ctrl_world_ros.cli.main:main',
            'world_model_node = ctrl_world_ros.ros.world_model_node:main',
            'sim_robot_node = ctrl_world_ros.ros.sim_robot_node:main',
            'policy_client_node = ctrl_world_ros.ros.policy_client_node:main',
            'ctrl-world-demo = ctrl_world_ros.ros.demo:main',
        ],
    },
)
