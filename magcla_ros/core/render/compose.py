"""Frames made into pictures: captions, panels side by side, the keyframe strip (Fig. 6)."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from magcla_ros.core.render.episodes import EpisodeStates, StepInfo


# ------------------------------------------------------------------------------ captions

def _font(size: int) -> Any:
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def caption_lines(info: StepInfo) -> tuple[str, str]:
    """Return the two caption lines of a step: progress, then the fingers that work."""
    first = f'step {info.step:3d}   rotation error {info.rotation_error:.2f} rad'
    if info.success:
        first += '   success'
    second = ('disabled: ' + ', '.join(info.faults)) if info.faults else 'all fingers working'
    return first, second


def draw_caption(frame: np.ndarray, title: str, info: StepInfo | None) -> np.ndarray:
    """Return a copy of ``frame`` with ``title`` at the top and the step's caption below."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(np.ascontiguousarray(frame))
    size = max(9, round(image.height / 26))
    font = _font(size)
    overlay = Image.new('RGBA', image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    pad = max(2, size // 3)
    if title:
        draw.rectangle((0, 0, image.width, size + 2 * pad), fill=(0, 0, 0, 110))
        draw.text((pad, pad), title, font=font, fill=(255, 255, 255, 255))
    if info is not None:
        first, second = caption_lines(info)
        top = image.height - 2 * size - 3 * pad
        draw.rectangle((0, top, image.width, image.height), fill=(0, 0, 0, 110))
        draw.text((pad, top + pad), first, font=font,
                  fill=(120, 255, 120, 255) if info.success else (255, 255, 255, 255))
        draw.text((pad, top + 2 * pad + size), second, font=font,
                  fill=(255, 150, 90, 255) if info.faults else (255, 255, 255, 255))
    return np.asarray(Image.alpha_composite(image.convert('RGBA'), overlay).convert('RGB'))


def captioned(frames: Sequence[np.ndarray], episode: EpisodeStates) -> list[np.ndarray]:
    """``frames`` of ``episode`` with its title and each step's caption."""
    return [draw_caption(frame, episode.title, episode.info(i)) for i, frame in enumerate(frames)]


# ------------------------------------------------------------------------------ layouts

def side_by_side(panels: Sequence[Sequence[np.ndarray]]) -> list[np.ndarray]:
    """Frames of several panels next to each other; a shorter panel holds its last frame."""
    if not panels or any(len(p) == 0 for p in panels):
        raise ValueError('side_by_side needs at least one panel, none of them empty')
    length = max(len(p) for p in panels)
    return [np.concatenate([p[min(i, len(p) - 1)] for p in panels], axis=1)
            for i in range(length)]


def keyframe_steps(length: int, count: int) -> list[int]:
    """``count`` state indices spread evenly from the first state to the last."""
    if count < 1:
        raise ValueError(f'keyframes: need at least 1, got {count}')
    return sorted({int(round(i)) for i in np.linspace(0, length - 1, min(count, length))})


def keyframe_strip(rows: Sequence[tuple[str, EpisodeStates, Mapping[int, np.ndarray]]],
                   count: int) -> np.ndarray:
    """Lay out the paper's Fig. 6: one row per run, ``count`` keyframes each, step below each.

    ``rows`` are (label, episode, its uncaptioned frames by state index: at least those of
    :func:`keyframe_steps`); labels read "(a) ...", "(b) ...".
    """
    from PIL import Image, ImageDraw

    if not rows:
        raise ValueError('keyframe_strip needs at least one row')
    height, width = rows[0][2][0].shape[:2]
    size = max(10, round(height / 22))
    font = _font(size)
    gap, line = max(4, width // 60), size + max(4, size // 2)
    columns = max(len(keyframe_steps(len(episode), count)) for _, episode, _ in rows)
    labels = [f'({chr(ord("a") + index)}) {label}' for index, (label, _, _) in enumerate(rows)]
    widest = max(font.getlength(label) for label in labels)
    strip = Image.new('RGB', (max(gap + columns * (width + gap), int(widest) + 2 * gap),
                              len(rows) * (line + height + line + gap) + gap), 'white')
    draw = ImageDraw.Draw(strip)
    top = gap
    for label, (_, episode, frames) in zip(labels, rows):
        draw.text((gap, top), label, font=font, fill='black')
        top += line
        for column, step in enumerate(keyframe_steps(len(episode), count)):
            left = gap + column * (width + gap)
            strip.paste(Image.fromarray(np.ascontiguousarray(frames[step])), (left, top))
            info = episode.info(step)
            text = f'step {info.step}, {info.rotation_error:.2f} rad'
            if info.faults:
                text += ' (' + ', '.join(info.faults) + ' off)'
            draw.text((left, top + height + 2), text, font=font,
                      fill=(0, 130, 0) if info.success else 'black')
        top += height + line + gap
    return np.asarray(strip)
