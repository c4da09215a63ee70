"""ament style, as ament_flake8 and ament_pep257 check it: 99 columns, pep257 docstrings."""
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
CHECKED = ['magcla_ros', 'test', 'bench', 'tools', 'setup.py']


def test_flake8() -> None:
    result = subprocess.run([sys.executable, '-m', 'flake8', *CHECKED], cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


def test_pep257_docstrings_of_the_package() -> None:
    result = subprocess.run([sys.executable, '-m', 'pydocstyle', 'magcla_ros'], cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
