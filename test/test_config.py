"""Configuration loading: the folder is found, and bad values name their key."""
import dataclasses
import pathlib
from typing import Literal

import pytest

from magcla_ros.core.files.config import config_dir, ConfigError, from_mapping, load_yaml


@dataclasses.dataclass
class Example:
    rate: float = 1.0
    count: int = 2
    mode: Literal['a', 'b'] = 'a'
    hidden: tuple[int, ...] = (256, 256)
    name: str | None = None

    def validate(self) -> None:
        if self.rate <= 0:
            raise ValueError(f'rate: must be positive, got {self.rate}')


def test_config_dir_holds_the_hand_config() -> None:
    assert (config_dir() / 'hand.yaml').is_file()
    assert 'agents' in load_yaml('hand.yaml')


def test_a_checkout_reads_its_own_config(monkeypatch: pytest.MonkeyPatch) -> None:
    # From a source checkout the files beside the code win over an installed copy (which may
    # be another version's).
    monkeypatch.delenv('MAGCLA_CONFIG_DIR', raising=False)
    assert config_dir() == pathlib.Path(__file__).resolve().parents[1] / 'config'


def test_config_dir_override(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / 'hand.yaml').write_text('agents: {}\n')
    monkeypatch.setenv('MAGCLA_CONFIG_DIR', str(tmp_path))
    assert config_dir() == tmp_path
    monkeypatch.setenv('MAGCLA_CONFIG_DIR', str(tmp_path / 'missing'))
    with pytest.raises(ConfigError, match='not a folder'):
        config_dir()


def test_from_mapping_converts_and_keeps_defaults() -> None:
    value = from_mapping(Example, {'rate': 3, 'hidden': [64, 64, 64], 'mode': 'b'}, 'x')
    assert value == Example(rate=3.0, count=2, mode='b', hidden=(64, 64, 64))
    assert isinstance(value.rate, float)


@pytest.mark.parametrize('mapping, key', [
    ({'rate': 'fast'}, 'train.rate'),
    ({'count': 1.5}, 'train.count'),
    ({'count': True}, 'train.count'),
    ({'mode': 'c'}, 'train.mode'),
    ({'hidden': [64, 'x']}, 'train.hidden[1]'),
    ({'rate': -1.0}, 'train.rate'),
    ({'sped': 1}, 'sped'),
])
def test_bad_values_name_the_key(mapping: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace('[', r'\[').replace(']', r'\]')):
        from_mapping(Example, mapping, 'train')


def test_invalid_yaml_names_the_file(tmp_path: pathlib.Path) -> None:
    path = tmp_path / 'broken.yaml'
    path.write_text('agents: [unclosed\n')
    with pytest.raises(ConfigError, match='broken.yaml: invalid YAML'):
        load_yaml(str(path))
    path.write_text('- just\n- a list\n')
    with pytest.raises(ConfigError, match='expected a mapping'):
        load_yaml(str(path))


def test_yaml_never_constructs_python_objects(tmp_path: pathlib.Path) -> None:
    path = tmp_path / 'evil.yaml'
    marker = tmp_path / 'pwned'
    path.write_text(f'x: !!python/object/apply:os.system ["touch {marker}"]\n')
    with pytest.raises(ConfigError):
        load_yaml(str(path))
    assert not marker.exists()
