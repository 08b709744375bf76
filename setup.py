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

import os
from glob import glob

from setuptools import Distribution, find_packages, setup

# setuptools has no install_data of its own; this is the (distutils) one it runs.
install_data = Distribution().get_command_class('install_data')

PACKAGE_NAME = 'casstereo_ros'
SHARE = f'share/{PACKAGE_NAME}'

# Executables. colcon installs them into lib/casstereo_ros (see setup.cfg),
# which is where `ros2 run casstereo_ros <name>` looks; pip puts them in
# <venv>/bin. `casstereo` is the ROS-side wrapper of casstereo_core's command line
# (it adds `replay` and `demo`); `python -m casstereo_core.cli` stays ROS-free.
CONSOLE_SCRIPTS = [
    'casstereo = casstereo_ros.cli:main',
    'stereo_node = casstereo_ros.node:main',
    'replay = casstereo_ros.replay:main',
]

# pip puts the console scripts into <prefix>/bin, so for `ros2 run` in a pip-installed
# prefix each ROS executable also gets a launcher in lib/casstereo_ros that runs
# <prefix>/bin/<name> (see launchers/).
LAUNCHERS = ['launchers/stereo_node', 'launchers/replay']


class InstallDataWithLaunchers(install_data):
    """install_data, plus LAUNCHERS in <prefix>/lib/casstereo_ros unless this same install
    has put the console scripts there (colcon, through setup.cfg's install_scripts)."""

    def run(self):
        lib_dir = os.path.abspath(os.path.join(self.install_dir, 'lib', PACKAGE_NAME))
        scripts_dir = self.get_finalized_command('install').install_scripts
        scripts_in_lib = (self.distribution.have_run.get('install_scripts')
                          and os.path.abspath(scripts_dir) == lib_dir)
        if not scripts_in_lib:
            self.data_files = [*self.data_files, (f'lib/{PACKAGE_NAME}', LAUNCHERS)]
        super().run()
        for path in self.get_outputs():
            if os.path.dirname(os.path.abspath(path)) == lib_dir:
                os.chmod(path, 0o755)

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
            'weights/*.int8.xml',
            'weights/*.int8.bin',
        ],
    },
    data_files=[
        ('share/ament_index/resource_index/packages',
            [f'resource/{PACKAGE_NAME}']),
        (SHARE, ['package.xml']),
        (f'{SHARE}/config', sorted(glob('config/*.yaml'))),
        (f'{SHARE}/launch', sorted(glob('launch/*.py'))),
        *[(f'{SHARE}/{bag}', sorted(glob(f'{bag}/*'))) for bag in sorted(glob('bags/*'))],
    ],
    install_requires=INSTALL_REQUIRES,
    extras_require={'test': ['pytest'], 'onnx': ['onnx', 'onnxruntime', 'openvino'],
                    'quantize': ['onnx', 'openvino', 'nncf']},
    zip_safe=False,
    cmdclass={'install_data': InstallDataWithLaunchers},
    entry_points={
        'console_scripts': CONSOLE_SCRIPTS,
    },
)
