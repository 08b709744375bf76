"""Packaging for casstereo_ros (ament_python layout, also pip-installable).

Two import packages ship from this one distribution:

* ``casstereo_core`` -- the pure Python/PyTorch stereo library; its model
  presets and shipped weights are package data, read through
  ``importlib.resources``, so they work from a plain ``pip install`` too.
* ``casstereo_ros`` -- the thin ROS 2 adapter around it.

The ``data_files`` below put the ament index marker, ``package.xml``, the
config files and the launch files where ``colcon build`` and
``ament_index_python`` expect them (``<prefix>/share/...``).
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = 'casstereo_ros'
SHARE = f'share/{PACKAGE_NAME}'

# Executables. colcon installs them into lib/casstereo_ros (see setup.cfg),
# which is where `ros2 run casstereo_ros <name>` looks; pip puts them in
# <venv>/bin. Later issues append `stereo_node` and `replay` here.
CONSOLE_SCRIPTS = [
    'casstereo = casstereo_core.cli:main',
]

# torch is deliberately absent: an unpinned `torch` requirement makes pip
# pull the multi-GB CUDA build. The exact pin lives in requirements.txt;
# GPU users install the CUDA build matching their driver first (README.md).
INSTALL_REQUIRES = [
    'numpy',
    'opencv-python-headless',
    'safetensors',
    'pyyaml',
    'tqdm',
]

setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    description='Learned stereo matching (cascade cost volumes) for ROS 2',
    license='Apache-2.0',
    maintainer='casstereo developers',
    maintainer_email='casstereo@example.com',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={
        'casstereo_core': [
            'presets/*.yaml',
            'weights/*.safetensors',
        ],
    },
    data_files=[
        ('share/ament_index/resource_index/packages',
            [f'resource/{PACKAGE_NAME}']),
        (SHARE, ['package.xml']),
        (f'{SHARE}/config', sorted(glob('config/*.yaml'))),
        (f'{SHARE}/config/presets', sorted(glob('config/presets/*.yaml'))),
        (f'{SHARE}/launch', sorted(glob('launch/*.py'))),
    ],
    install_requires=INSTALL_REQUIRES,
    extras_require={'test': ['pytest']},
    zip_safe=False,
    entry_points={
        'console_scripts': CONSOLE_SCRIPTS,
    },
)
