"""Register magcla_ros in the venv's ament index and make the venv find that index by itself.

ament_index_python looks packages up through AMENT_PREFIX_PATH. The ROS wheels install their
resource index under the venv root (``<venv>/share/ament_index``), and so does this package's
marker (setup.py data_files) on a regular install. An editable install (``make venv``) does not
install data_files, so this script links the marker, ``package.xml``, ``config/``,
``launch/`` and ``meshes/`` (the hand's, for ``package://magcla_ros/meshes/...``) of the
source tree into ``<venv>/share`` the way colcon's ``--symlink-install`` does. The .pth hook
prepends the venv root to AMENT_PREFIX_PATH at interpreter start. Its name sorts before
``ros_wheels_bootstrapper.pth``, which re-executes Python with LD_LIBRARY_PATH set, so the
variable is already there for the re-executed process.
"""
import argparse
import pathlib
import sys
import sysconfig

HOOK_NAME = 'magcla_ros_ament_prefix.pth'
HOOK_LINE = (
    "import os, sys; p = os.environ.get('AMENT_PREFIX_PATH', ''); "
    "sys.prefix in p.split(os.pathsep) or os.environ.__setitem__("
    "'AMENT_PREFIX_PATH', os.pathsep.join(x for x in (sys.prefix, p) if x))\n"
)


PACKAGE = 'magcla_ros'
SOURCE = pathlib.Path(__file__).resolve().parents[1]


def _link(target: pathlib.Path, link: pathlib.Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target)


def main() -> None:
    """Link the package into the venv's ament index and write the .pth hook."""
    # No options; a parser so that --help explains rather than installs.
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    if sys.prefix == sys.base_prefix:
        sys.exit('install_ament_hook.py must run inside the virtual environment')
    share = pathlib.Path(sys.prefix) / 'share'
    _link(SOURCE / 'resource' / PACKAGE,
          share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE)
    for name in ('package.xml', 'config', 'launch', 'meshes'):
        if (SOURCE / name).exists():
            _link(SOURCE / name, share / PACKAGE / name)
    site_packages = pathlib.Path(sysconfig.get_paths()['purelib'])
    hook = site_packages / HOOK_NAME
    hook.write_text(HOOK_LINE)
    print(f'ament hook: {hook}')


if __name__ == '__main__':
    main()
