"""Contact sheets: a grid of frames with labels (the README image, quick looks at recordings)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def contact_sheet(images: list[np.ndarray], labels: list[str] | None = None, columns: int = 4,
                  scale: float = 0.5, path: str | Path | None = None) -> np.ndarray:
    """Tile RGB (or grey) uint8 images into one RGB image, each with a label; write PNG to ``path``."""
    import cv2

    tiles = []
    for k, img in enumerate(images):
        im = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        im = cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1 else im.copy()
        if labels:
            cv2.rectangle(im, (0, 0), (im.shape[1], 18), (0, 0, 0), -1)
            cv2.putText(im, labels[k], (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(im)
    h, w = tiles[0].shape[:2]
    rows = []
    for r in range(0, len(tiles), columns):
        row = tiles[r:r + columns]
        row += [np.zeros((h, w, 3), np.uint8)] * (columns - len(row))
        rows.append(np.hstack(row))
    sheet = np.vstack(rows)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.png")
        cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        tmp.replace(path)
    return sheet


def sequence_contact_sheet(seq, path: str | Path, n: int = 8, columns: int = 4, scale: float = 0.5) -> Path:
    """Contact sheet of ``n`` frames evenly spread over a recording, labelled with index, time and mean grey."""
    idx = np.unique(np.linspace(0, len(seq) - 1, n).round().astype(int))
    images, labels = [], []
    want = set(int(i) for i in idx)
    frames = (seq[int(i)] for i in idx) if seq.random_access else (f for f in seq if f.index in want)
    for f in frames:
        img = f.color_u8 if f.color_u8 is not None else f.grey_u8
        images.append(img)
        labels.append(f"#{f.index}  t={f.timestamp - seq.timestamps[0]:.1f}s  grey {f.grey_u8.mean():.0f}")
    contact_sheet(images, labels, columns=columns, scale=scale, path=path)
    return Path(path)
