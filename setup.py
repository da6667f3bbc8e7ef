from glob import glob

from setuptools import find_packages, setup

package_name = 'hyperkin_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # globs, so an empty config/ (or config/urdf/) still builds
        ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
        ('share/' + package_name + '/config/urdf', sorted(glob('config/urdf/*.urdf'))),
        # `ros2 launch hyperkin_ros hyperkin.launch.py`
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    # `pip install hyperkin_ros[fleet]`: hyperkin fleet (Dask) and its Parquet summary
    extras_require={'fleet': ['dask>=2024.1', 'distributed>=2024.1', 'pyarrow>=14']},
    zip_safe=True,
    maintainer='hyperkin_ros maintainers',
    maintainer_email='maintainers@hyperkin-ros.example.com',
    description=('Per-link velocity/acceleration/jerk fields of robot arms '
                 '(numpy multidual product-of-exponentials core) for ROS 2 Jazzy.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'hyperkin = hyperkin_ros.cli:main',
            'hyperkin_node = hyperkin_ros.node:main',
            'hyperkin_demo = hyperkin_ros.demo:main',
        ],
    },
)
