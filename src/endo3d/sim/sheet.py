"""Contact sheet: one PNG with a labelled thumbnail of every frame of a capture set."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endo3d.io.images import read_image, write_png


def _thumb(img: np.ndarray, width: int, label: str) -> np.ndarray:
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    h = round(img.shape[0] * width / img.shape[1])
    t = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    bar = np.zeros((18, width, 3), np.uint8)
    cv2.putText(bar, label[: width // 7], (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1, cv2.LINE_AA)
    return np.vstack([t, bar])


def contact_sheet(set_dir: str | Path, out_png: str | Path, thumb_width: int = 240, columns: int = 8) -> Path:
    """Write a contact sheet of a capture set: calibration views, then each scene's pattern and white frames.

    Pattern frames are shown with a gain (x4) so the dim laser on a dark frame is visible.
    """
    set_dir = Path(set_dir)
    items: list[tuple[str, Path, float]] = []
    items += [(f"cam {p.stem}", p, 1.0) for p in sorted((set_dir / "calib" / "camera").glob("*.png"))]
    items += [(f"proj {p.stem}", p, 4.0 if "pattern" in p.stem else 1.0)
              for p in sorted((set_dir / "calib" / "projector").glob("*.png"))]
    for d in sorted((set_dir / "scenes").iterdir()) if (set_dir / "scenes").exists() else []:
        items.append((f"{d.name} pattern", d / "pattern.png", 4.0))
        items.append((f"{d.name} white", d / "white.png", 1.0))
    if not items:
        raise ValueError(f"{set_dir}: no frames to show")
    thumbs = []
    for label, p, gain in items:
        img = read_image(p)
        if gain != 1.0:
            img = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        thumbs.append(_thumb(img, thumb_width, label))
    h = max(t.shape[0] for t in thumbs)
    thumbs = [np.vstack([t, np.zeros((h - t.shape[0], thumb_width, 3), np.uint8)]) for t in thumbs]
    while len(thumbs) % columns:
        thumbs.append(np.zeros_like(thumbs[0]))
    rows = [np.hstack(thumbs[i:i + columns]) for i in range(0, len(thumbs), columns)]
    sheet = np.vstack(rows)
    out_png = Path(out_png)
    write_png(out_png, sheet)
    return out_png


def overview_figure(set_dir: str | Path, out_png: str | Path, scene: str = "polyp_cap_8mm") -> Path:
    """A four-panel picture of one scene: white-light frame, pattern frame, ground-truth depth (mm), a board view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    set_dir = Path(set_dir)
    d = set_dir / "scenes" / scene
    white = read_image(d / "white.png")
    pattern = read_image(d / "pattern.png")
    depth = np.load(d / "depth.npy")
    boards = sorted((set_dir / "calib" / "projector").glob("*_pattern.png"))
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.2), dpi=110)
    ax[0, 0].imshow(white)
    ax[0, 0].set_title(f"white-light frame ({scene})")
    ax[0, 1].imshow(np.clip(pattern.astype(np.float32) * 3.0, 0, 255).astype(np.uint8))
    ax[0, 1].set_title("pattern frame (laser line, gain x3)")
    im = ax[1, 0].imshow(depth, cmap="turbo")
    ax[1, 0].set_title("ground-truth depth z")
    fig.colorbar(im, ax=ax[1, 0], label="mm", fraction=0.046, pad=0.02)
    if boards:
        b = read_image(boards[0])
        ax[1, 1].imshow(np.clip(b.astype(np.float32) * 3.0, 0, 255).astype(np.uint8))
        ax[1, 1].set_title(f"calibration pair: {boards[0].name} (gain x3)")
    for a in ax.ravel():
        a.set_axis_off()
    fig.tight_layout()
    out_png = Path(out_png)
    tmp = out_png.with_name(out_png.name + ".part.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out_png)
    return out_png
