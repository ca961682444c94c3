"""Pictures of depth: one module for the trainer, ``jobs/evaluate.py``, ``jobs/infer.py`` and ``jobs/compare_runs.py``.

Every depth and error image carries a colour bar in metres, so a picture can be read on its
own: depth on a fixed log scale ``[d_min, d_max]`` (near = warm, far = cool, TURBO), LiDAR
error on a fixed linear scale ``[0, err_max]`` (JET on black).  Fixed ranges make the colours
mean the same metres in every image, camera and evaluation.

* ``colorize_depth`` / ``colorize_error``: the colour maps alone (uint8 RGB, the input's size);
* ``depth_colorbar`` / ``error_colorbar``: a horizontal strip with ticks in metres, its top value
  written at its right end with the unit (``80 m``);
* ``depth_image``: a depth map with its bar underneath; ``depth_mosaic``: the six-camera picture
  of one sample (images, depth + bar, error + bar), with ``cameras``: the camera names above the
  columns and the rows named on the left;
* ``write_png`` (RGB) and ``write_depth_png16`` (metric depth, uint16 = metres x 256), atomically;
* ``plot_curves``: metric-against-step line plots (matplotlib, headless).
"""
from __future__ import annotations

import io
import math
import os
from pathlib import Path

import cv2
import numpy as np

from pipeline.fileio import write_atomic

DEPTH_PNG_SCALE = 256.0  # uint16 depth PNG = metres x 256 (the shards' LiDAR convention; max 255.99 m)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ----------------------------------------------------------------------------- colour maps


def _depth_t(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """Position in [0, 1] of ``depth`` (metres) on the log scale from d_min to d_max."""
    d = np.clip(np.asarray(depth, dtype=np.float64), d_min, d_max)
    return np.log(d / d_min) / np.log(d_max / d_min)


def _check_range(d_min: float, d_max: float) -> None:
    if not (0 < d_min < d_max):
        raise ValueError(f"depth colour range must satisfy 0 < d_min < d_max, got [{d_min}, {d_max}]")


def colorize_depth(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """depth [H,W] metres -> uint8 [H,W,3] RGB, log scale over the fixed range [d_min, d_max]
    (near = warm, far = cool) so colours mean the same metres in every image and evaluation."""
    _check_range(d_min, d_max)
    u8 = np.round((1.0 - _depth_t(depth, d_min, d_max)) * 255.0).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)


def colorize_error(pred: np.ndarray, gt: np.ndarray, err_max: float) -> np.ndarray:
    """|pred - gt| at LiDAR pixels (gt > 0) -> uint8 [H,W,3] RGB on black, fixed range [0, err_max] metres.
    Points are dilated to 3x3 so sparse returns stay visible in a small image."""
    valid = gt > 0
    err = np.where(valid, np.abs(pred - gt), 0.0)
    u8 = np.round(np.clip(err / err_max, 0.0, 1.0) * 255.0).astype(np.uint8)
    col = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    kernel = np.ones((3, 3), np.uint8)
    grown = cv2.dilate(valid.astype(np.uint8), kernel) > 0
    col_grown = cv2.dilate(col * valid[..., None].astype(np.uint8), kernel)  # max over neighbours: a point's colour
    out = np.zeros_like(col)
    out[grown] = col_grown[grown]
    return out


# ----------------------------------------------------------------------------- colour bars


def _bar_scale(width: int) -> float:
    """Text and bar size for a strip ``width`` pixels wide: readable on a 96-px camera image and on a
    4800-px mosaic alike."""
    return float(np.clip(width / 600.0, 0.6, 2.5))


def depth_ticks(d_min: float, d_max: float) -> list[float]:
    """Round metre values (1-2-5 per decade) inside [d_min, d_max], plus both ends."""
    ticks = {float(d_min), float(d_max)}
    for e in range(math.floor(math.log10(d_min)) - 1, math.ceil(math.log10(d_max)) + 1):
        for m in (1, 2, 5):
            v = m * 10.0**e
            if d_min < v < d_max:
                ticks.add(v)
    return sorted(ticks)


def _fmt_m(v: float) -> str:
    return f"{v:.1f}" if v < 1 else f"{v:.0f}" if abs(v - round(v)) < 1e-9 else f"{v:.1f}"


def _strip(width: int, colours: np.ndarray, ticks: list[tuple[float, str]], label: str) -> np.ndarray:
    """A white strip ``width`` wide: the colour ramp ``colours`` [width,3] as a band, tick marks at
    positions t in [0, 1] with their text, and ``label`` (the top value and its unit) right-aligned
    under the right end, where the ramp's top is; a tick mark is drawn there too."""
    s = _bar_scale(width)
    band_h, text_h = max(4, round(8 * s)), max(9, round(14 * s))
    h = band_h + text_h + max(2, round(4 * s))
    out = np.full((h, width, 3), 255, np.uint8)
    out[:band_h] = colours[None]
    font_scale, thick = 0.33 * s, max(1, round(s))
    (lw, _), _ = cv2.getTextSize(label, _FONT, font_scale, thick)
    usable = width - lw - round(6 * s)  # tick labels stay left of the unit label
    last_right = -(10**9)
    for t, text in ticks:
        x = int(round(t * (width - 1)))
        out[band_h:band_h + max(2, round(3 * s)), max(0, x - thick // 2):x + max(1, thick - thick // 2)] = 0
        (tw, _), _ = cv2.getTextSize(text, _FONT, font_scale, thick)
        left = int(np.clip(x - tw // 2, 0, max(0, width - tw)))
        if left <= last_right + round(3 * s) or left + tw > usable:
            continue  # would overlap its neighbour or the label: skip this tick's text (the mark stays)
        cv2.putText(out, text, (left, h - max(2, round(3 * s))), _FONT, font_scale, (0, 0, 0), thick, cv2.LINE_AA)
        last_right = left + tw
    if usable > 0:
        cv2.putText(out, label, (width - lw - 1, h - max(2, round(3 * s))), _FONT, font_scale, (0, 0, 0), thick,
                    cv2.LINE_AA)
    return out


def depth_colorbar(width: int, d_min: float, d_max: float) -> np.ndarray:
    """uint8 [h, width, 3] RGB: the depth colours of ``colorize_depth`` from d_min (left) to d_max
    (right) on its log scale, ticked in metres."""
    _check_range(d_min, d_max)
    t = np.linspace(0.0, 1.0, width)
    ramp = colorize_depth(d_min * (d_max / d_min) ** t[None, :], d_min, d_max)[0]
    ticks = [(float(_depth_t(v, d_min, d_max)), _fmt_m(v)) for v in depth_ticks(d_min, d_max) if v < d_max]
    return _strip(width, ramp, ticks + [(1.0, "")], f"{_fmt_m(d_max)} m")


def error_colorbar(width: int, err_max: float) -> np.ndarray:
    """uint8 [h, width, 3] RGB: the error colours of ``colorize_error`` from 0 to err_max metres."""
    if not err_max > 0:
        raise ValueError(f"error colour range must be > 0 m, got {err_max}")
    u8 = np.round(np.linspace(0, 255, width)).astype(np.uint8)[None, :]
    ramp = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)[0]
    step = _nice_step(err_max / 5)
    ticks = [(v / err_max, _fmt_m(v)) for v in np.arange(0.0, err_max + 1e-9, step) if v / err_max < 0.999]
    return _strip(width, ramp, ticks + [(1.0, "")], f"{_fmt_m(err_max)} m")


def _nice_step(x: float) -> float:
    e = 10.0 ** math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * e >= x:
            return m * e
    return 10 * e


def depth_image(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """depth [H,W] metres -> uint8 [H+h, W, 3] RGB: ``colorize_depth`` with its colour bar underneath."""
    return np.concatenate([colorize_depth(depth, d_min, d_max), depth_colorbar(depth.shape[1], d_min, d_max)], 0)


def depth_mosaic(images: np.ndarray, pred: np.ndarray, gt: np.ndarray | None, d_min: float, d_max: float,
                 err_max: float = 5.0, cameras: list[str] | None = None) -> np.ndarray:
    """The six-camera picture of one sample.

    images [N,3,H,W] float RGB in [0,1]; pred [N,H,W] metres; gt [N,H,W] metres (0 = no LiDAR)
    or None (no LiDAR: no error row).  Returns uint8 RGB, columns = cameras in ring order:
    row 0 the images (H), row 1 predicted depth (``colorize_depth``, H) and its colour bar,
    row 2 the LiDAR error (``colorize_error``, H) and its colour bar.  With ``cameras`` (N names)
    a header strip names each column and a left margin names each row ("image", "depth, log",
    "|pred - LiDAR|"), so the picture is [hdr + rows, margin + N*W, 3]; without, [rows, N*W, 3].
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"depth_mosaic: images must be [N,3,H,W], got {images.shape}")
    n, _, h, w = images.shape
    if pred.shape != (n, h, w) or (gt is not None and gt.shape != (n, h, w)):
        raise ValueError(f"depth_mosaic: pred {pred.shape} and gt {None if gt is None else gt.shape} "
                         f"must be {(n, h, w)}")
    rgb = np.round(np.clip(images.transpose(0, 2, 3, 1), 0, 1) * 255).astype(np.uint8)
    rows = [np.concatenate(list(rgb), axis=1),
            np.concatenate([colorize_depth(pred[i], d_min, d_max) for i in range(n)], axis=1),
            depth_colorbar(n * w, d_min, d_max)]
    names = ["image", "depth, log", None]
    if gt is not None:
        rows += [np.concatenate([colorize_error(pred[i], gt[i], err_max) for i in range(n)], axis=1),
                 error_colorbar(n * w, err_max)]
        names += ["|pred - LiDAR|", None]
    if cameras is None:
        return np.concatenate(rows, axis=0)
    if len(cameras) != n:
        raise ValueError(f"depth_mosaic: {len(cameras)} camera names for {n} cameras")
    return _labelled(rows, names, list(cameras), w)


def _text_block(height: int, width: int, text: str, scale: float, centre: bool) -> np.ndarray:
    """A white [height, width, 3] block with ``text`` in black, centred (or left-aligned), vertically centred;
    the font is shrunk to fit the width."""
    out = np.full((height, width, 3), 255, np.uint8)
    thick = max(1, round(scale * 1.5))
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, thick)
    while tw > width - 4 and scale > 0.25:
        scale *= 0.9
        (tw, th), _ = cv2.getTextSize(text, _FONT, scale, thick)
    x = max(2, (width - tw) // 2) if centre else 4
    cv2.putText(out, text, (x, (height + th) // 2), _FONT, scale, (0, 0, 0), thick, cv2.LINE_AA)
    return out


def _labelled(rows: list[np.ndarray], names: list[str | None], cameras: list[str], w: int) -> np.ndarray:
    scale = float(np.clip(w / 260.0, 0.35, 1.6))
    (lw, lh), _ = cv2.getTextSize("|pred - LiDAR|", _FONT, scale, max(1, round(scale * 1.5)))
    margin = lw + 10
    header = np.concatenate([_text_block(lh + 12, w, c, scale, True) for c in cameras], axis=1)
    out = [np.concatenate([np.full((header.shape[0], margin, 3), 255, np.uint8), header], axis=1)]
    for row, name in zip(rows, names):
        label = (_text_block(row.shape[0], margin, name, scale, False) if name
                 else np.full((row.shape[0], margin, 3), 255, np.uint8))
        out.append(np.concatenate([label, row], axis=1))
    return np.concatenate(out, axis=0)


# ----------------------------------------------------------------------------- files


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """RGB uint8 [H,W,3] -> PNG, atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"cv2.imencode failed for {str(path)!r}")
    write_atomic(path, buf.tobytes())


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """depth [H,W] metres -> uint16 [H,W] = round(metres x 256), 0 = none; beyond 255.99 m saturates."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)


def write_depth_png16(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Metric depth [H,W] metres -> 16-bit grey PNG (value / 256 = metres, as KITTI and the shards), atomically."""
    ok, buf = cv2.imencode(".png", depth_to_png16(depth))
    if not ok:
        raise RuntimeError(f"cv2.imencode failed for {str(path)!r}")
    write_atomic(path, buf.tobytes())


# ----------------------------------------------------------------------------- curves


def plot_curves(series: dict[str, list[tuple[float, float]]], path: str | os.PathLike, *, title: str,
                xlabel: str, ylabel: str) -> dict:
    """One line per entry of ``series`` ({label: [(x, y), ...]}) in one PNG, written atomically.

    Returns ``{"labels": [...], "points": {label: n}}``: what was drawn (an empty series draws
    nothing and is left out, so a caller can report it)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.2), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    drawn = {}
    for label, pts in series.items():
        if not pts:
            continue
        xs, ys = zip(*pts)
        ax.plot(xs, ys, marker="o" if len(pts) < 30 else None, markersize=3, linewidth=1.4, label=label)
        drawn[label] = len(pts)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(Path(path), buf.getvalue())
    return {"labels": [line.get_label() for line in ax.get_lines()], "points": drawn}
