"""Images in and out: validation, grids with labels, PNG/GIF files, notebook display, error colours.

Everything accepts (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) arrays, uint8 or
float in [0, 1] (numpy or torch), so renders from either backend, or any other
picture, can be gridded, saved and shown the same way.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from lego.utils import atomic_path
from lego.viz.inputs import ArrayLike, _to_numpy

__all__ = ["error_colormap", "LABEL_SIZE", "image_grid", "save_png", "save_gif", "show"]

if TYPE_CHECKING:  # pragma: no cover
    import matplotlib.axes
    from PIL import ImageFont


def error_colormap(
    values: ArrayLike, vmax: float | None = None, cmap: str = "magma", vmin: float = 0.0
) -> np.ndarray:
    """Map per-vertex errors to colours for :func:`lego.viz.render_mesh` (``color=``).

    Args:
        values: (N,) errors (e.g. metres). Non-finite entries are shown grey.
        vmax: value mapped to the top of the colormap; ``None`` uses the largest
            finite value. Values are clipped to ``[vmin, vmax]``.
        cmap: matplotlib colormap name.
        vmin: value mapped to the bottom (default 0: errors are non-negative).

    Returns:
        (N, 3) float64 sRGB colours in [0, 1].
    """
    import matplotlib

    x = _to_numpy(values, "values")
    if x.ndim != 1:
        raise ValueError(f"values must have shape (N,), got {x.shape}")
    x = x.astype(np.float64)
    finite = np.isfinite(x)
    if vmax is None:
        vmax = float(x[finite].max()) if finite.any() else 1.0
    if not np.isfinite(vmax) or not np.isfinite(vmin):
        raise ValueError("vmin and vmax must be finite")
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip((np.where(finite, x, vmin) - vmin) / span, 0.0, 1.0)
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise ValueError(f"unknown colormap {cmap!r}") from exc
    out = np.asarray(cm(t))[:, :3].astype(np.float64)
    out[~finite] = 0.5
    return out


def _as_image(image: Any, name: str = "image") -> np.ndarray:
    """Validate an image; return uint8 (H, W), (H, W, 3) or (H, W, 4).

    Floats must lie in [0, 1] and are scaled to 0..255; (H, W, 1) is squeezed.
    """
    a = _to_numpy(image, name)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"{name} must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} is empty: shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.bool_:
        return (a.astype(np.uint8) * 255)
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        if a.min() < 0 or a.max() > 1:
            raise ValueError(f"float {name} must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}]")
        return (a * 255.0 + 0.5).astype(np.uint8)
    if np.issubdtype(a.dtype, np.integer):
        if a.min() < 0 or a.max() > 255:
            raise ValueError(f"integer {name} must lie in [0, 255]")
        return a.astype(np.uint8)
    raise ValueError(f"{name} has unsupported dtype {a.dtype}")


def _to_rgb(a: np.ndarray) -> np.ndarray:
    """uint8 (H, W), (H, W, 3) or (H, W, 4) -> (H, W, 3)."""
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.shape[2] == 4:
        # Composite on white: transparent pixels should look like empty grid space.
        alpha = a[:, :, 3:4].astype(np.float64) / 255.0
        return (a[:, :, :3] * alpha + 255.0 * (1 - alpha) + 0.5).astype(np.uint8)
    return a


#: Label height in pixels when ``image_grid`` is not told one: about matplotlib's 10 pt
#: at 100 dpi, so grid labels read like the axis labels of the plots beside them.
LABEL_SIZE = 14


@functools.lru_cache(maxsize=8)
def _label_font(size: int = LABEL_SIZE) -> tuple[ImageFont.ImageFont, int]:
    """A TrueType font ``size`` px high and the height in pixels of one label line for it.

    The font is DejaVu Sans, which matplotlib bundles (so it is there wherever the
    plots work); PIL's bitmap default is about 11 px and cannot be scaled. If the
    file cannot be read, PIL's own scalable default font is used at the same size.
    """
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    try:
        path = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans"), fallback_to_default=True)
        font = ImageFont.truetype(path, size)
    except (OSError, ValueError):
        font = ImageFont.load_default(size=size)
    probe = ImageDraw.Draw(Image.new("RGB", (8, 8)))
    box = probe.textbbox((0, 0), "Ag|", font=font)
    return font, int(box[3] - box[1]) + 4


def _draw_labels(
    grid: np.ndarray, labels: Sequence[str], font: ImageFont.ImageFont, ncols: int, cell: tuple[int, int, int, int], pad: int
) -> np.ndarray:
    """Write each label centred in the strip above its cell, one line per ``\\n``.

    ``cell`` is (strip height, line height, h, w) in pixels.
    """
    from PIL import Image, ImageDraw

    lh, line, h, w = cell
    pil = Image.fromarray(grid)
    draw = ImageDraw.Draw(pil)
    for i, label in enumerate(labels):
        r, c = divmod(i, ncols)
        for k, text in enumerate(str(label).split("\n")):
            # Shorten lines that would spill into the neighbouring cell.
            while text and draw.textlength(text, font=font) > w:
                text = text[:-2] + "…" if len(text) > 1 else ""
            tw = draw.textlength(text, font=font)
            x = pad + c * (w + pad) + (w - tw) / 2
            y = pad + r * (lh + h + pad) + 2 + k * line
            draw.text((x, y), text, fill=(20, 20, 20), font=font)
    return np.asarray(pil).copy()


def image_grid(
    images: Sequence[ArrayLike],
    ncols: int | None = None,
    labels: Sequence[str] | None = None,
    pad: int = 4,
    background: tuple[int, int, int] = (255, 255, 255),
    label_size: int = LABEL_SIZE,
) -> np.ndarray:
    """Tile images into one RGB image, optionally with a text label above each tile.

    Cells are the size of the largest image (tiles are centred in their cell).
    With ``h, w`` the cell size, ``L`` the label strip height (0 without labels;
    as many lines as the longest label has) and ``R = ceil(n / ncols)`` rows,
    the result is ``(R * (L + h) + (R + 1) * pad, ncols * w + (ncols + 1) * pad, 3)``.

    For a picture a student can read, keep tiles at least 160 px and rows at most
    about 5 tiles of that size: use more rows rather than smaller tiles.

    Args:
        images: list of (H, W), (H, W, 3) or (H, W, 4) images (uint8, or float in [0, 1]).
        ncols: tiles per row; ``None`` puts all in one row.
        labels: one string per image, or ``None``; ``"\\n"`` starts a second line. A line
            wider than its tile is shortened with an ellipsis.
        pad: pixels between tiles and around the border.
        background: RGB uint8 fill.
        label_size: label font height in pixels (DejaVu Sans).

    Returns:
        (H_grid, W_grid, 3) uint8.
    """
    if len(images) == 0:
        raise ValueError("image_grid needs at least one image")
    imgs = [_to_rgb(_as_image(im, f"images[{i}]")) for i, im in enumerate(images)]
    n = len(imgs)
    ncols = n if ncols is None else ncols
    if isinstance(ncols, bool) or not isinstance(ncols, (int, np.integer)) or ncols < 1:
        raise ValueError(f"ncols must be a positive int, got {ncols!r}")
    ncols = min(int(ncols), n)
    if isinstance(pad, bool) or not isinstance(pad, (int, np.integer)) or pad < 0:
        raise ValueError(f"pad must be a non-negative int, got {pad!r}")
    if labels is not None and len(labels) != n:
        raise ValueError(f"got {len(labels)} labels for {n} images")
    nrows = -(-n // ncols)
    h = max(im.shape[0] for im in imgs)
    w = max(im.shape[1] for im in imgs)
    if isinstance(label_size, bool) or not isinstance(label_size, (int, np.integer)) or label_size < 1:
        raise ValueError(f"label_size must be a positive int, got {label_size!r}")
    font, line = _label_font(int(label_size)) if labels is not None else (None, 0)
    lh = 2 + line * max(str(t).count("\n") + 1 for t in labels) if labels is not None else 0

    H = nrows * (lh + h) + (nrows + 1) * pad
    W = ncols * w + (ncols + 1) * pad
    grid = np.empty((H, W, 3), dtype=np.uint8)
    grid[:] = np.asarray(background, dtype=np.uint8)
    for i, im in enumerate(imgs):
        r, c = divmod(i, ncols)
        y0 = pad + r * (lh + h + pad) + lh + (h - im.shape[0]) // 2
        x0 = pad + c * (w + pad) + (w - im.shape[1]) // 2
        grid[y0 : y0 + im.shape[0], x0 : x0 + im.shape[1]] = im
    if labels is not None:
        grid = _draw_labels(grid, labels, font, ncols, (lh, line, h, w), pad)
    return grid


def save_png(path: str | os.PathLike, image: ArrayLike) -> Path:
    """Write ``image`` ((H, W), (H, W, 3) or (H, W, 4); uint8 or float in [0, 1]) as PNG.

    The image is validated before anything touches the disk, and the file is
    written to a temporary name and moved into place, so a failure never leaves
    a partial or empty file behind.

    Returns:
        the destination path.
    """
    from PIL import Image

    a = _as_image(image)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(a)).save(tmp, format="PNG")
    return path


def save_gif(path: str | os.PathLike, frames: Sequence[ArrayLike], fps: float = 8) -> Path:
    """Write ``frames`` (same-shape images) as a looping GIF at ``fps`` frames/second.

    Validated first, written atomically (see :func:`save_png`). Note that PIL
    merges consecutive identical frames (adding up their durations), so a GIF of
    a symmetric object may hold fewer frames than given.

    Returns:
        the destination path.
    """
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("save_gif needs at least one frame")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    arrs = [_to_rgb(_as_image(f, f"frames[{i}]")) for i, f in enumerate(frames)]
    if any(a.shape != arrs[0].shape for a in arrs):
        raise ValueError(f"all frames must have the same shape, got {sorted({a.shape for a in arrs})}")
    pils = [Image.fromarray(np.ascontiguousarray(a)) for a in arrs]
    path = Path(path)
    with atomic_path(path) as tmp:
        pils[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=pils[1:],
            duration=max(int(round(1000.0 / fps)), 10),
            loop=0,
        )
    return path


def show(
    image: ArrayLike,
    ax: matplotlib.axes.Axes | None = None,
    title: str | None = None,
    *,
    colorbar: str | None = None,
    vmin: float = 0.0,
    vmax: float | None = None,
    cmap: str = "magma",
    max_px: int = 1600,
) -> matplotlib.axes.Axes:
    """Show an image in a notebook (imshow, no axes); returns the Axes.

    Without ``ax``, the figure is the image's own size: one image pixel is one
    pixel of the figure at its dpi (the axes fill the figure, no margins), so
    a 160 px tile stays 160 px in the notebook's stored output. Only an image
    larger than ``max_px`` on a side is scaled down.

    Args:
        image: (H, W), (H, W, 3) or (H, W, 4); uint8 or float in [0, 1].
        ax: draw here; None makes a new figure sized to the image's pixels.
        title: optional axes title.
        colorbar: the label (with units) of a colorbar drawn beside the image, for
            pictures coloured by :func:`error_colormap`; ``vmin``, ``vmax`` and ``cmap``
            must be the values the colours were made with. None: no colorbar.
        vmin, vmax, cmap: the colorbar's scale (``vmax`` is required with ``colorbar``).
        max_px: largest side, in figure pixels, before the image is scaled down.
    """
    import matplotlib.pyplot as plt

    a = _as_image(image)
    if colorbar is not None and (vmax is None or not np.isfinite(vmax) or not np.isfinite(vmin) or vmax <= vmin):
        raise ValueError(f"a colorbar needs finite vmin < vmax, got vmin={vmin!r}, vmax={vmax!r}")
    cax = None
    if ax is None:
        h, w = a.shape[:2]
        dpi = float(plt.rcParams["figure.dpi"])
        scale = min(1.0, max_px / max(h, w))
        iw, ih = w * scale / dpi, h * scale / dpi  # inches
        # The colorbar gets its own strip to the right, so the image keeps its pixels.
        extra = 0.95 if colorbar is not None else 0.0
        fig = plt.figure(figsize=(iw + extra, ih), dpi=dpi)
        ax = fig.add_axes((0.0, 0.0, iw / (iw + extra), 1.0))
        if colorbar is not None:
            cax = fig.add_axes(((iw + 0.1) / (iw + extra), 0.08, 0.14 / (iw + extra), 0.84))
    ax.imshow(a, cmap="gray" if a.ndim == 2 else None, vmin=0, vmax=255, interpolation="antialiased")
    ax.set_axis_off()
    if title is not None:
        ax.set_title(title)
    if colorbar is not None:
        import matplotlib

        try:
            colormap = matplotlib.colormaps[cmap]
        except KeyError as exc:
            raise ValueError(f"unknown colormap {cmap!r}") from exc
        mappable = matplotlib.cm.ScalarMappable(matplotlib.colors.Normalize(vmin, vmax), colormap)
        if cax is None:  # the caller's axes: take the bar's room from them, as matplotlib does
            ax.figure.colorbar(mappable, ax=ax, label=colorbar, fraction=0.046, pad=0.02)
        else:
            ax.figure.colorbar(mappable, cax=cax, label=colorbar)
    return ax
