from glob import glob

from setuptools import find_packages, setup

package_name = 'slvs_sim'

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
        'Rig and pipe model, fringe image renderer, robot motion; nodes sim_camera and '
        'sim_egm_robot.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_camera = slvs_sim.nodes.sim_camera:main',
            'sim_egm_robot = slvs_sim.nodes.sim_egm_robot:main',
            'render_preview = slvs_sim.preview:main',
        ],
    },
)
