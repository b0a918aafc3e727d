from glob import glob

from setuptools import find_packages, setup

package_name = 'modelo_omnidireccional'

# ros2 run modelo_omnidireccional <name>: the seed's executable names, plus the simulator; each
# one's main behind nodes/entry.py's stop handler (a stop while starting is a clean exit).
NODES = {
    'omni_odometry_node': 'omni_odometry_node',
    'omni_sim_node': 'omni_sim_node',
    'laser_detector_node': 'laser_detector_node',
    'trajectory_follower_node': 'trajectory_follower_node',
    'ekf_node': 'ekf_node',
}

setup(
    name=package_name,
    version='1.0.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/worlds', glob('worlds/*')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools', 'numpy', 'pyyaml'],
    extras_require={'test': ['pytest', 'filterpy']},
    zip_safe=True,
    maintainer='modelo_omnidireccional maintainers',
    maintainer_email='maintainers@modelo-omnidireccional.org',
    description='Odometry, LiDAR landmarks, EKF and trajectory following for a Mecanum robot.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            f'{exe} = {package_name}.nodes.entry:{module}' for exe, module in NODES.items()
        ],
    },
)
