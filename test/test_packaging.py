"""Checks of the installed layout, on real builds of this tree (no mocks).

* the wheel `pip wheel` builds: ament index marker, package.xml, config,
  presets and weights inside casstereo_core, the console script;
* a `colcon build` install space: the same files where ROS 2 looks for
  them, the `casstereo` executable in lib/casstereo_ros, and
  ament_index_python finding the package;
* package.xml: format 3, and a rosdep key for every third-party module
  the code imports.

The builds run on a copy of the files a clean clone would hold (tracked
plus untracked-but-not-ignored), so they leave no build/ or *.egg-info in
the working tree and never see stale outputs in it.
"""

import ast
import configparser
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from importlib.util import find_spec
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = 'casstereo_ros'
FIRST_PARTY = {'casstereo_core', 'casstereo_ros'}
ENTRY_POINTS = {'casstereo': 'casstereo_ros.cli:main', 'stereo_node': 'casstereo_ros.node:main',
                'replay': 'casstereo_ros.replay:main'}
MARKER = f'share/ament_index/resource_index/packages/{PKG}'
BUILD_TIMEOUT_S = 240

# Import name -> rosdep key. A module missing here fails test (c): add it
# to this table and declare the key in package.xml.
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'cv2': 'python3-opencv',
    'yaml': 'python3-yaml',
    'torch': 'python3-torch',
    'torchvision': 'python3-torchvision',
    'scipy': 'python3-scipy',
    'skimage': 'python3-skimage',
    'PIL': 'python3-pil',
    'tqdm': 'python3-tqdm',
    'rosbags': 'python3-rosbags-pip',
    'safetensors': 'python3-safetensors-pip',
    'mcap': 'python3-mcap-pip',
    'onnx': 'python3-onnx-pip',
    'onnxruntime': 'python3-onnxruntime-pip',
    'openvino': 'python3-openvino-pip',
    'nncf': 'python3-nncf-pip',
    'pytest': 'python3-pytest',
    'rclpy': 'rclpy',
    'ament_index_python': 'ament_index_python',
    'launch': 'launch',
    'launch_ros': 'launch_ros',
    'message_filters': 'message_filters',
    'cv_bridge': 'cv_bridge',
}
# ROS message/interface packages import under their own (rosdep) name.
ROS_INTERFACE_MODULE = re.compile(r'^[a-z][a-z0-9_]*_(msgs|interfaces|srvs)$')
ROS_INTERFACE_KEYS = {'builtin_interfaces'}

# rosdep key -> the pip distribution in requirements.txt providing it.
PIP_FOR_KEY = {
    'python3-numpy': 'numpy',
    'python3-opencv': 'opencv-python-headless',
    'python3-yaml': 'pyyaml',
    'python3-torch': 'torch',
    'python3-scipy': 'scipy',
    'python3-skimage': 'scikit-image',
    'python3-tqdm': 'tqdm',
    'python3-rosbags-pip': 'rosbags',
    'python3-safetensors-pip': 'safetensors',
    'python3-mcap-pip': 'mcap',
    'python3-onnx-pip': 'onnx',
    'python3-onnxruntime-pip': 'onnxruntime',
    'python3-openvino-pip': 'openvino',
    'python3-nncf-pip': 'nncf',
    'python3-pytest': 'pytest',
}

# Never copied, even when .gitignore is missing or incomplete: top-level
# outputs of builds and runs, and caches anywhere.
_TOP_LEVEL_OUTPUTS = {'.git', '.venv', 'build', 'install', 'log', 'out',
                      'runs', 'dist', '.pytest_cache'}


def _ignored_dir(parts):
    """Whether a directory, given by its repo-relative parts, is output."""
    parts = list(parts)
    return bool(parts) and (
        parts[0] in _TOP_LEVEL_OUTPUTS
        or any(p == '__pycache__' or p.endswith('.egg-info') for p in parts))


def _clone_files():
    """Relative paths of the files a clean clone of the tree would hold."""
    try:
        res = subprocess.run(
            ['git', 'ls-files', '-z', '--cached', '--others',
             '--exclude-standard'],
            cwd=REPO, capture_output=True, check=True, timeout=60)
        names = [Path(n) for n in res.stdout.decode().split('\0') if n]
        return [n for n in names if (REPO / n).is_file()
                and not _ignored_dir(n.parts[:-1])]
    except (OSError, subprocess.SubprocessError):
        found = []
        for root, dirs, files in os.walk(REPO):
            here = Path(root).relative_to(REPO).parts
            dirs[:] = [d for d in dirs if not _ignored_dir(here + (d,))]
            found += [Path(root, f).relative_to(REPO) for f in files]
        return found


def _run(cmd, cwd, env=None, timeout=BUILD_TIMEOUT_S):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, (
        f'{" ".join(map(str, cmd))} exited {res.returncode}\n'
        f'--- stdout ---\n{res.stdout[-6000:]}\n'
        f'--- stderr ---\n{res.stderr[-6000:]}')
    return res


def _globbed(pattern):
    """Repo-relative POSIX paths of the clone's files matching a glob."""
    return sorted(p.relative_to(REPO).as_posix() for p in REPO.glob(pattern)
                  if p.is_file())


@pytest.fixture(scope='module')
def source_copy(tmp_path_factory):
    dst = tmp_path_factory.mktemp('src') / PKG
    for rel in _clone_files():
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dst / rel)
    return dst


@pytest.fixture(scope='module')
def wheel(source_copy, tmp_path_factory):
    out = tmp_path_factory.mktemp('wheel')
    _run([sys.executable, '-m', 'pip', 'wheel', '-q', '--no-deps',
          '--no-build-isolation', '-w', out, source_copy], cwd=out)
    wheels = list(out.glob(f'{PKG}-*.whl'))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _colcon_executable():
    if find_spec('colcon_core') is None:
        return None
    beside = Path(sys.executable).parent / 'colcon'
    return str(beside) if beside.exists() else shutil.which('colcon')


@pytest.fixture(scope='module')
def colcon_install(source_copy, tmp_path_factory):
    colcon = _colcon_executable()
    if colcon is None:
        pytest.skip('colcon is not importable in this interpreter '
                    '(pip install colcon-core colcon-ros '
                    'colcon-python-setup-py)')
    work = tmp_path_factory.mktemp('colcon')
    env = dict(os.environ)
    env['COLCON_HOME'] = str(work / 'colcon_home')  # no user defaults.yaml
    for var in ('COLCON_DEFAULTS_FILE', 'COLCON_PREFIX_PATH'):
        env.pop(var, None)
    _run([colcon, '--log-base', work / 'log', 'build',
          '--base-paths', source_copy,
          '--build-base', work / 'build',
          '--install-base', work / 'install'], cwd=work, env=env)
    prefix = work / 'install' / PKG
    assert prefix.is_dir(), f'colcon did not build {PKG}'
    return prefix


# --- (a) wheel ---------------------------------------------------------

def test_wheel_holds_ament_files_presets_and_console_script(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        dist_info = next(n.split('/')[0] for n in names
                         if n.endswith('.dist-info/METADATA'))
        entry_points = zf.read(f'{dist_info}/entry_points.txt').decode()
        metadata = zf.read(f'{dist_info}/METADATA').decode()
        cli_source = (zf.read('casstereo_ros/cli.py').decode()
                      if 'casstereo_ros/cli.py' in names else None)
    data = dist_info.replace('.dist-info', '.data') + '/data/'

    assert data + MARKER in names
    assert data + f'share/{PKG}/package.xml' in names
    for rel in _globbed('config/*.yaml'):
        assert data + f'share/{PKG}/{rel}' in names, rel
    for rel in _globbed('launch/*.py'):
        assert data + f'share/{PKG}/{rel}' in names, rel

    for init in ('casstereo_core/__init__.py', 'casstereo_ros/__init__.py'):
        assert init in names, init
    if (REPO / 'casstereo_core' / 'data').is_dir():
        assert 'casstereo_core/data/__init__.py' in names, (
            'casstereo_core/data is not in the wheel (no __init__.py?)')
    assert not any(n.startswith('test/') for n in names)

    presets = _globbed('casstereo_core/presets/*.yaml')
    assert presets, 'casstereo_core/presets/ holds no *.yaml preset'
    for rel in presets + _globbed('casstereo_core/weights/*.safetensors') + _globbed('casstereo_core/weights/*.int8.*'):
        assert rel in names, f'{rel} is not package data in the wheel'

    eps = configparser.ConfigParser(delimiters=('=',))
    eps.optionxform = str
    eps.read_string(entry_points)
    scripts = {k: v for k, v in eps['console_scripts'].items()}
    for name, target in ENTRY_POINTS.items():
        assert scripts.get(name) == target, scripts
    assert cli_source is not None, 'casstereo_ros/cli.py missing from wheel'
    tree = ast.parse(cli_source)
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'main'
               for n in tree.body), 'casstereo_ros.cli defines no main()'

    version = ET.parse(REPO / 'package.xml').getroot().findtext('version')
    assert wheel.name.startswith(f'{PKG}-{version}-'), wheel.name

    # torch stays out of install_requires (unpinned it pulls the CUDA
    # build); everything that is required is pinned in requirements.txt.
    requires = [line.split(':', 1)[1].strip() for line in metadata.splitlines()
                if line.startswith('Requires-Dist:') and 'extra ==' not in line]
    req_names = {_dist_name(r) for r in requires}
    assert 'torch' not in req_names, requires
    pinned = _pinned_requirements()
    assert req_names <= set(pinned), req_names - set(pinned)


# --- (b) colcon install space ------------------------------------------

def test_colcon_install_layout(colcon_install):
    prefix = colcon_install
    assert (prefix / MARKER).is_file()
    assert (prefix / 'share' / PKG / 'package.xml').is_file()
    exe = prefix / 'lib' / PKG / 'casstereo'
    assert exe.is_file(), sorted(p.name for p in (prefix / 'lib').iterdir())
    assert os.access(exe, os.X_OK), f'{exe} is not executable'
    for rel in _globbed('config/*.yaml'):
        assert (prefix / 'share' / PKG / rel).is_file(), rel

    site = next(prefix.glob('lib/python3*/site-packages'))
    presets = _globbed('casstereo_core/presets/*.yaml')
    assert presets, 'casstereo_core/presets/ holds no *.yaml preset'
    for rel in presets:
        assert (site / rel).is_file(), rel


def _install_env(prefix):
    site = next(prefix.glob('lib/python3*/site-packages'))
    return dict(os.environ, AMENT_PREFIX_PATH=str(prefix),
                PYTHONPATH=os.pathsep.join(
                    [str(site)] + os.environ.get('PYTHONPATH', '').split(
                        os.pathsep)).rstrip(os.pathsep))


def test_colcon_installed_executable_runs(colcon_install):
    # What `source install/setup.bash && ros2 run casstereo_ros casstereo`
    # does: the install space's site-packages first, run from elsewhere so
    # the source tree cannot shadow it.
    env = _install_env(colcon_install)
    res = _run([sys.executable, '-c',
                'import casstereo_core, casstereo_ros; '
                'print(casstereo_core.__file__)'],
               cwd=colcon_install, env=env, timeout=120)
    assert Path(res.stdout.strip().splitlines()[-1]).is_relative_to(
        colcon_install)
    _run([colcon_install / 'lib' / PKG / 'casstereo', '--help'],
         cwd=colcon_install, env=env, timeout=120)


def test_ament_index_finds_colcon_install(colcon_install):
    env = dict(os.environ, AMENT_PREFIX_PATH=str(colcon_install))
    res = _run([sys.executable, '-c',
                'from ament_index_python.packages import '
                'get_package_share_directory as g; '
                f'print(g({PKG!r}))'],
               cwd=colcon_install, env=env, timeout=60)
    found = Path(res.stdout.strip().splitlines()[-1])
    assert found.resolve() == (colcon_install / 'share' / PKG).resolve()


# --- (c) package.xml ---------------------------------------------------

def _package_xml():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    return root


def _depends(root, *tags):
    keys = set()
    for tag in tags + ('depend',):
        keys |= {el.text.strip() for el in root.iter(tag) if el.text}
    return keys


def test_package_xml_format_3_and_metadata():
    root = _package_xml()
    assert root.findtext('name') == PKG
    assert root.findtext('version') == '0.1.0'
    assert (root.findtext('description') or '').strip()
    assert root.find('maintainer').get('email') == 'casstereo@example.com'
    assert root.findtext('license') == 'Apache-2.0'
    assert root.findtext('export/build_type') == 'ament_python'


class _ImportCollector(ast.NodeVisitor):
    """Top-level names of absolute imports, minus optional ones (imports
    guarded by `try: ... except ImportError`)."""

    def __init__(self):
        self.names = set()
        self._optional = 0

    def visit_Try(self, node):
        guards = any(_catches_import_error(h.type) for h in node.handlers)
        self._optional += guards
        for child in node.body:
            self.visit(child)
        self._optional -= guards
        for child in node.handlers + node.orelse + node.finalbody:
            self.visit(child)

    visit_TryStar = visit_Try

    def visit_Import(self, node):
        if not self._optional:
            self.names |= {a.name.split('.')[0] for a in node.names}

    def visit_ImportFrom(self, node):
        if not self._optional and node.level == 0 and node.module:
            self.names.add(node.module.split('.')[0])


def _catches_import_error(expr):
    if expr is None:
        return True
    exprs = expr.elts if isinstance(expr, ast.Tuple) else [expr]
    return any(isinstance(e, ast.Name) and e.id in
               ('ImportError', 'ModuleNotFoundError', 'Exception')
               for e in exprs)


def _third_party_imports(files, local=()):
    found = {}
    for path in files:
        collector = _ImportCollector()
        collector.visit(ast.parse(path.read_text(), filename=str(path)))
        for name in collector.names:
            if (name in sys.stdlib_module_names or name in FIRST_PARTY
                    or name in local):
                continue
            found.setdefault(name, []).append(path.relative_to(REPO))
    return found


def _rosdep_key(module):
    if module in ROSDEP_KEYS:
        return ROSDEP_KEYS[module]
    if ROS_INTERFACE_MODULE.match(module) or module in ROS_INTERFACE_KEYS:
        return module
    return None


def _check_declared(imports, declared, what):
    unmapped = {m: f for m, f in imports.items() if _rosdep_key(m) is None}
    assert not unmapped, (
        f'no rosdep key known for {sorted(unmapped)} (imported in '
        f'{unmapped}); add it to ROSDEP_KEYS here and to package.xml')
    missing = {_rosdep_key(m): f for m, f in imports.items()
               if _rosdep_key(m) not in declared}
    assert not missing, f'package.xml lacks {what} for {missing}'


def _py_files(*dirs):
    return sorted(p for d in dirs for p in (REPO / d).rglob('*.py')
                  if '__pycache__' not in p.parts)


def test_package_xml_declares_every_imported_module():
    root = _package_xml()
    sources = _py_files('casstereo_core', 'casstereo_ros', 'launch')
    assert sources, 'no Python sources found'
    _check_declared(_third_party_imports(sources),
                    _depends(root, 'exec_depend'), 'an exec_depend')

    tests = _py_files('test')
    local = {p.stem for p in tests} | {p.name for p in (REPO / 'test').iterdir()
                                       if p.is_dir()}
    _check_declared(_third_party_imports(tests, local),
                    _depends(root, 'exec_depend', 'test_depend'),
                    'an exec_depend or test_depend')


def test_casstereo_core_imports_no_ros():
    # casstereo_core is the ROS-free half: it must import without rclpy.
    imports = _third_party_imports(_py_files('casstereo_core'))
    ros = {m: f for m, f in imports.items()
           if _rosdep_key(m) == m or m.startswith(('rcl', 'ament_'))}
    assert not ros, f'casstereo_core imports ROS modules: {ros}'


def _dist_name(requirement):
    name = re.match(r'[A-Za-z0-9._-]+', requirement.strip()).group(0)
    return re.sub(r'[-_.]+', '-', name).lower()


def _pinned_requirements():
    pins = {}
    for line in (REPO / 'requirements.txt').read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            assert '==' in line, f'requirements.txt: {line!r} is not pinned'
            pins[_dist_name(line)] = line.split('==', 1)[1].strip()
    return pins


def test_python_rosdep_keys_are_pinned_in_requirements():
    pins = _pinned_requirements()
    assert pins.get('torch') == '2.13.0'
    declared = _depends(_package_xml(), 'exec_depend', 'test_depend')
    for key in sorted(k for k in declared if k.startswith('python3-')):
        assert key in PIP_FOR_KEY, f'{key}: add its pip name to PIP_FOR_KEY'
        assert _dist_name(PIP_FOR_KEY[key]) in pins, (
            f'{key} is declared but {PIP_FOR_KEY[key]} is not pinned in '
            'requirements.txt')
