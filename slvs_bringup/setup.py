from glob import glob

from setuptools import find_packages, setup

package_name = 'slvs_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='SLVS developers',
    maintainer_email='slvs@example.com',
    description=(
        'Start scripts, parameters, path optimizer, recording, reports and integration '
        'tests of SLVS.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'bringup = slvs_bringup.bringup:main',
            'calibrate = slvs_bringup.calibrate:main',
            'path_optimizer = slvs_bringup.path_optimizer:main',
        ],
    },
)
