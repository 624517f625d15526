"""Simple line plots as PNG files, drawn with Pillow alone (no plotting stack is a dependency).

``Panel`` is one set of axes: a title, axis labels and ``Series`` (x, y, colour, optional band
lo/hi drawn as a translucent fill, optional dashed style for reference lines). ``save_figure``
stacks panels vertically into one PNG. Axis ranges come from the data with "nice" ticks
(1, 2, 5 x 10^k; whole numbers only on an axis of counts such as generations, ``Panel.integer_x``);
NaN points break a line. Every series is one legend entry.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
WIDTH = 960
PANEL_HEIGHT = 380
MARGIN_L, MARGIN_R, MARGIN_T, MARGIN_B = 80, 200, 34, 46


@dataclass
class Series:
    label: str
    x: np.ndarray
    y: np.ndarray
    color: tuple[int, int, int] | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    dashed: bool = False
    width: int = 2


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: list[Series] = field(default_factory=list)
    integer_x: bool = False  # x counts something (generations): ticks at whole numbers only


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def nice_ticks(lo: float, hi: float, target: int = 6, *, integer: bool = False) -> list[float]:
    """About ``target`` round tick values covering [lo, hi]; with ``integer``, whole numbers only
    (a step of at least 1, never 2.5)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return [0.0, 1.0]
    if hi <= lo:
        hi = lo + (abs(lo) if lo else 1.0)
    raw = (hi - lo) / max(1, target)
    mag = 10.0 ** math.floor(math.log10(raw))
    steps = (1, 2, 2.5, 5, 10)
    if integer:
        mag = max(mag, 1.0)
        steps = (1, 2, 5, 10) if mag == 1.0 else steps
    step = next(m * mag for m in steps if m * mag >= raw)
    start = math.floor(lo / step) * step
    ticks = []
    v = start
    while v <= hi + step * 1e-9:
        ticks.append(round(v, 10))
        v += step
    if ticks[-1] < hi:
        ticks.append(round(ticks[-1] + step, 10))
    return ticks


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 10000 or abs(v) < 0.01:
        return f"{v:.2g}"
    return f"{v:g}"


def _segments(xs: np.ndarray, ys: np.ndarray) -> list[list[tuple[float, float]]]:
    out: list[list[tuple[float, float]]] = []
    cur: list[tuple[float, float]] = []
    for x, y in zip(xs, ys):
        if math.isfinite(x) and math.isfinite(y):
            cur.append((float(x), float(y)))
        elif cur:
            out.append(cur)
            cur = []
    if cur:
        out.append(cur)
    return out


def axis_ticks(panel: Panel) -> tuple[list[float], list[float]]:
    """(x ticks, y ticks) of a panel, from its data; the first and last tick bound each axis."""
    xs_all, ys_all = [], []
    for s in panel.series:
        xs_all.append(np.asarray(s.x, float))
        for arr in (s.y, s.lo, s.hi):
            if arr is not None:
                ys_all.append(np.asarray(arr, float))
    xcat = np.concatenate(xs_all) if xs_all else np.array([0.0, 1.0])
    ycat = np.concatenate(ys_all) if ys_all else np.array([0.0, 1.0])
    xcat, ycat = xcat[np.isfinite(xcat)], ycat[np.isfinite(ycat)]
    xlo, xhi = (float(xcat.min()), float(xcat.max())) if xcat.size else (0.0, 1.0)
    ylo, yhi = (float(ycat.min()), float(ycat.max())) if ycat.size else (0.0, 1.0)
    return nice_ticks(xlo, xhi, integer=panel.integer_x), nice_ticks(ylo, yhi, 5)


def _draw_panel(img: Image.Image, box: tuple[int, int, int, int], panel: Panel) -> None:
    draw = ImageDraw.Draw(img, "RGBA")
    x0, y0, x1, y1 = box
    ax0, ay0, ax1, ay1 = x0 + MARGIN_L, y0 + MARGIN_T, x1 - MARGIN_R, y1 - MARGIN_B
    f_title, f_tick, f_label = _font(15), _font(12), _font(13)
    draw.text((ax0, y0 + 8), panel.title, fill=(0, 0, 0), font=f_title)
    xt, yt = axis_ticks(panel)
    xlo, xhi, ylo, yhi = xt[0], xt[-1], yt[0], yt[-1]

    def px(x: float, y: float) -> tuple[float, float]:
        return (ax0 + (x - xlo) / (xhi - xlo) * (ax1 - ax0), ay1 - (y - ylo) / (yhi - ylo) * (ay1 - ay0))

    for t in yt:
        _, yy = px(xlo, t)
        draw.line([(ax0, yy), (ax1, yy)], fill=(225, 225, 225), width=1)
        draw.text((ax0 - 6, yy), _fmt(t), fill=(60, 60, 60), font=f_tick, anchor="rm")
    for t in xt:
        xx, _ = px(t, ylo)
        draw.line([(xx, ay0), (xx, ay1)], fill=(235, 235, 235), width=1)
        draw.text((xx, ay1 + 6), _fmt(t), fill=(60, 60, 60), font=f_tick, anchor="mt")
    draw.rectangle([ax0, ay0, ax1, ay1], outline=(90, 90, 90), width=1)
    draw.text(((ax0 + ax1) / 2, y1 - 16), panel.xlabel, fill=(0, 0, 0), font=f_label, anchor="mm")
    draw.text((x0 + 6, (ay0 + ay1) / 2), panel.ylabel, fill=(0, 0, 0), font=f_label, anchor="lm")
    for i, s in enumerate(panel.series):
        color = s.color or PALETTE[i % len(PALETTE)]
        x = np.asarray(s.x, float)
        if s.lo is not None and s.hi is not None:
            lo, hi = np.asarray(s.lo, float), np.asarray(s.hi, float)
            ok = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(x)
            if ok.sum() >= 2:
                poly = [px(a, b) for a, b in zip(x[ok], hi[ok])] + [
                    px(a, b) for a, b in zip(x[ok][::-1], lo[ok][::-1])
                ]
                draw.polygon(poly, fill=(*color, 50))
        for seg in _segments(x, np.asarray(s.y, float)):
            pts = [px(a, b) for a, b in seg]
            if len(pts) == 1:
                draw.ellipse([pts[0][0] - 2, pts[0][1] - 2, pts[0][0] + 2, pts[0][1] + 2], fill=color)
            elif s.dashed:  # reference lines (two points); short steps would vanish in dashes
                for a, b in zip(pts[:-1], pts[1:]):
                    _dash(draw, a, b, color, s.width)
            else:
                draw.line(pts, fill=color, width=s.width, joint="curve")
        ly = ay0 + 4 + 18 * i
        if s.dashed:
            _dash(draw, (ax1 + 12, ly + 7), (ax1 + 36, ly + 7), color, 2)
        else:
            draw.line([(ax1 + 12, ly + 7), (ax1 + 36, ly + 7)], fill=color, width=3)
        draw.text((ax1 + 42, ly), s.label[:24], fill=(0, 0, 0), font=f_tick)


def _dash(
    draw: ImageDraw.ImageDraw,
    a: tuple[float, float],
    b: tuple[float, float],
    color: tuple[int, int, int],
    width: int,
    dash: float = 6.0,
) -> None:
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    if length == 0:
        return
    n = int(length // dash)
    for k in range(0, n, 2):
        t0, t1 = k * dash / length, min(1.0, (k + 1) * dash / length)
        draw.line(
            [
                (a[0] + (b[0] - a[0]) * t0, a[1] + (b[1] - a[1]) * t0),
                (a[0] + (b[0] - a[0]) * t1, a[1] + (b[1] - a[1]) * t1),
            ],
            fill=color,
            width=width,
        )


def save_figure(path: str | Path, panels: Sequence[Panel], *, title: str | None = None) -> Path:
    """Draw ``panels`` one under another into a PNG at ``path`` (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _figure(panels, title).save(path, format="PNG", optimize=True)
    return path


def figure_png_bytes(panels: Sequence[Panel], *, title: str | None = None) -> bytes:
    """The PNG ``save_figure`` would write, as bytes (for a caller that writes it atomically)."""
    buf = io.BytesIO()
    _figure(panels, title).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _figure(panels: Sequence[Panel], title: str | None) -> Image.Image:
    head = 30 if title else 0
    img = Image.new("RGB", (WIDTH, head + PANEL_HEIGHT * len(panels)), (255, 255, 255))
    if title:
        ImageDraw.Draw(img).text((12, 8), title, fill=(0, 0, 0), font=_font(16))
    for i, p in enumerate(panels):
        _draw_panel(img, (0, head + i * PANEL_HEIGHT, WIDTH, head + (i + 1) * PANEL_HEIGHT), p)
    return img
