"""``config/render.yaml``: the frame size, video rate, camera, goal offset and captions."""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from magcla_ros.core.files.config import ConfigError, from_mapping, load_yaml

MAX_SIZE = 4096


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A free camera: the point it looks at, its distance and its angles.

    No defaults here, nor in :class:`RenderConfig`: ``config/render.yaml`` is the one place.
    """

    lookat: tuple[float, ...]
    distance: float
    azimuth: float
    elevation: float

    def validate(self) -> None:
        """Refuse a camera that cannot frame anything."""
        if len(self.lookat) != 3:
            raise ValueError(f'camera.lookat: expected 3 numbers, got {list(self.lookat)}')
        if not self.distance > 0:
            raise ValueError(f'camera.distance: must be positive, got {self.distance}')


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """``config/render.yaml``: frame size, video rate, camera, goal offset, captions."""

    width: int
    height: int
    fps: float
    camera: CameraConfig
    goal_offset: tuple[float, ...]
    caption: bool

    def validate(self) -> None:
        """Refuse sizes, rates and offsets that cannot be drawn."""
        check_size(self.width, self.height)
        if not self.fps > 0:
            raise ValueError(f'fps: must be positive, got {self.fps}')
        if len(self.goal_offset) != 3:
            raise ValueError(f'goal_offset: expected 3 numbers, got {list(self.goal_offset)}')


def check_size(width: int, height: int) -> None:
    """``ValueError`` unless both are even integers in 16..4096 (H.264 wants even sizes)."""
    for name, value in (('width', width), ('height', height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or \
                not 16 <= value <= MAX_SIZE or value % 2:
            raise ValueError(f'{name}: must be an even number of pixels in 16..{MAX_SIZE}, '
                             f'got {value!r}')


def load_render_config(overrides: dict[str, Any] | None = None) -> RenderConfig:
    """Read ``config/render.yaml``; ``overrides`` replace top-level keys (``ConfigError``)."""
    values = load_yaml('render.yaml')
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    config = from_mapping(RenderConfig, values, 'render.yaml')
    if not given:
        return config
    try:
        return from_mapping(RenderConfig, {**values, **given}, 'render.yaml')
    except ConfigError as error:
        # The file alone was valid, so the error is a command-line value's: name its option.
        message = str(error)
        for key in given:
            message = message.replace(f'render.yaml.{key}:', f'--{key}:')
        raise ConfigError(message) from None
