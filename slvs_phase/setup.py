from glob import glob

from setuptools import find_packages, setup

package_name = 'slvs_phase'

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
        'Fringe patterns, phase decoding, cylinder axis and seam extraction; nodes '
        'trigger_driver, phase_decoder, feature_extractor.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'trigger_driver = slvs_phase.nodes.trigger_driver:main',
            'phase_decoder = slvs_phase.nodes.phase_decoder:main',
            'feature_extractor = slvs_phase.nodes.feature_extractor:main',
        ],
    },
)
