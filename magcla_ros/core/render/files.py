"""Frames to files and back: ``.mp4`` (H.264, imageio-ffmpeg) or ``.gif`` videos, PNG images."""
from __future__ import annotations

import os
import pathlib
from typing import Sequence

import numpy as np

VIDEO_SUFFIXES = ('.mp4', '.gif')


def write_video(path: str | os.PathLike[str], frames: Sequence[np.ndarray],
                fps: float) -> pathlib.Path:
    """Write ``frames`` as H.264 ``.mp4`` (imageio-ffmpeg's ffmpeg) or ``.gif``, atomically."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f'{path}: a video must end in {" or ".join(VIDEO_SUFFIXES)}')
    if not frames:
        raise ValueError(f'{path}: no frames to write')
    shape = frames[0].shape
    if any(f.shape != shape for f in frames) or len(shape) != 3 or shape[2] != 3:
        raise ValueError(f'{path}: frames must all be (height, width, 3), got {shape} and '
                         f'{sorted({f.shape for f in frames})}')
    if not fps > 0:
        raise ValueError(f'fps must be positive, got {fps}')
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f'.{path.stem}.partial{path.suffix}')
    try:
        if suffix == '.gif':
            _write_gif(partial, frames, fps)
        else:
            _write_mp4(partial, frames, fps)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def _write_mp4(path: pathlib.Path, frames: Sequence[np.ndarray], fps: float) -> None:
    import imageio_ffmpeg

    height, width = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=fps, codec='libx264', pix_fmt_out='yuv420p',
        macro_block_size=2, quality=7, output_params=['-movflags', '+faststart'])
    writer.send(None)  # start ffmpeg
    try:
        for frame in frames:
            writer.send(np.ascontiguousarray(frame, dtype=np.uint8))
    finally:
        writer.close()


def _write_gif(path: pathlib.Path, frames: Sequence[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(np.ascontiguousarray(f, dtype=np.uint8)) for f in frames]
    # GIF delays are whole centiseconds: 25 fps is exactly 4.
    images[0].save(path, format='GIF', save_all=True, append_images=images[1:], loop=0,
                   duration=round(1000.0 / fps))


def write_png(path: str | os.PathLike[str], image: np.ndarray) -> pathlib.Path:
    """Write an RGB image as PNG."""
    from PIL import Image

    path = pathlib.Path(path)
    if path.suffix.lower() != '.png':
        raise ValueError(f'{path}: keyframes are written as .png')
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(image)).save(path, format='PNG', optimize=True)
    return path


def read_video(path: str | os.PathLike[str]) -> tuple[tuple[int, int], list[np.ndarray]]:
    """Decode a video written by :func:`write_video`: ``((width, height), frames)``."""
    path = pathlib.Path(path)
    if path.suffix.lower() == '.gif':
        from PIL import Image, ImageSequence

        with Image.open(path) as image:
            frames = [np.asarray(f.convert('RGB')) for f in ImageSequence.Iterator(image)]
            return image.size, frames
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta['size']
    frames = [np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
              for data in reader]
    return (width, height), frames
