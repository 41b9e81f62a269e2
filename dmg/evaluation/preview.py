"""Stick-figure previews of a motion: an animated GIF or a PNG strip of poses.

Drawn with matplotlib (Agg) in a fixed orthographic three-quarter view of our Y-up world
(no 3-D axes: projecting ourselves is several times faster and gives a cleaner picture).
The camera follows the character's smoothed ground position over a world-fixed floor grid,
so travel is visible. Left limbs are blue, right limbs orange-red, the spine grey; bones are
drawn far to near. Keyframe poses are shown as ghosts all along the GIF and the figure turns
gold on a keyframe; feet are green while in ground contact.

GIFs are subsampled to at most 15 fps (keyframes are always among the frames shown) and each
GIF frame lasts exactly as long as the motion time it covers.

:func:`render_preview` draws one motion; :func:`render_comparison` draws several of the same
length in one picture (GIF columns or PNG rows, framed by the first), e.g. ground truth beside
in-betweening results for ``dmg eval --previews``.
"""

from __future__ import annotations

import io
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.io.atomic import atomic_path
from dmg.motion.contacts import detect_contacts, floor_levels
from dmg.motion.roles import JointRoles
from dmg.motion.skeleton import Motion, Skeleton

log = logging.getLogger(__name__)

__all__ = ["guess_foot_joints", "render_comparison", "render_preview"]

MAX_GIF_FPS = 15.0
AZIMUTH_DEG = 35.0  # camera yaw about +Y, from +Z towards +X
ELEVATION_DEG = 18.0

_COLOURS = {
    "left": "#2f6fd0",
    "right": "#e0552b",
    "centre": "#4a4f58",
    "key": "#e8a317",
    "ghost": "#e8a317",
    "contact": "#2bb24c",
    "foot": "#9aa0a8",
    "grid": "#d5d9de",
    "shadow": "#c4c8cd",
    "trail": "#b8c7dc",
}
# CMU ASF glues the side onto the bone name (lfemur, rtoes); only these words count, so
# "root" and "lowerback" are not read as sided.
_CMU_SIDED = {
    "hipjoint", "femur", "tibia", "foot", "toes", "clavicle", "humerus", "radius", "wrist",
    "hand", "fingers", "thumb",
}


# --------------------------------------------------------------------------------------------
# Skeleton roles by name


def joint_side(name: str) -> str:
    """``"left"``, ``"right"`` or ``"centre"`` from a joint name (Bandai ``Foot_L``, Mixamo
    ``LeftFoot``, CMU ``lfoot``)."""
    n = name.split(":")[-1].lower()
    if re.search(r"(^|[^a-z])left|^left", n) or re.search(r"[_.\s-]l$|^l[_.\s-]", n):
        return "left"
    if re.search(r"(^|[^a-z])right|^right", n) or re.search(r"[_.\s-]r$|^r[_.\s-]", n):
        return "right"
    if n[:1] in ("l", "r") and n[1:] in _CMU_SIDED:
        return "left" if n[0] == "l" else "right"
    return "centre"


def guess_foot_joints(skeleton: Skeleton) -> tuple[int, ...]:
    """Ankle and toe joints by name: left ankle, left toe, right ankle, right toe (those
    found). Uses :mod:`dmg.motion.roles` when it knows the skeleton, else a name search."""
    try:
        return tuple(JointRoles.from_skeleton(skeleton).contact_joints)
    except ValueError:  # roles not found by name: fall back to a looser search for feet
        pass
    found = []
    for side in ("left", "right"):
        for words in (("foot", "ankle"), ("toe", "ball")):
            for j, name in enumerate(skeleton.names):
                if joint_side(name) == side and any(w in name.lower() for w in words):
                    found.append(j)
                    break
    return tuple(found)


def _bones(skeleton: Skeleton) -> tuple[NDArray[np.int64], NDArray[np.int64], list[str]]:
    """Drawn bones (parent index, child index, side), skipping bones at or above the motion
    root (Bandai's static ``joint_Root`` sits on the floor under the hips)."""
    above = set()
    j = skeleton.root
    while j >= 0:
        above.add(j)
        j = int(skeleton.parents[j])
    par, chi, side = [], [], []
    for j in range(1, skeleton.num_joints):
        if j in above:
            continue
        p = int(skeleton.parents[j])
        par.append(p)
        chi.append(j)
        s_child, s_parent = joint_side(skeleton.names[j]), joint_side(skeleton.names[p])
        side.append(s_child if s_child != "centre" else s_parent)
    return np.array(par), np.array(chi), side


def _contacts(
    gpos: NDArray[np.floating], fps: float, foot_joints: Sequence[int]
) -> NDArray[np.bool_]:
    if not foot_joints:
        return np.zeros((len(gpos), 0), dtype=bool)
    return np.asarray(detect_contacts(gpos, fps, tuple(foot_joints)), dtype=bool)


# --------------------------------------------------------------------------------------------
# Projection


def view_basis(
    azimuth_deg: float = AZIMUTH_DEG, elevation_deg: float = ELEVATION_DEG
) -> NDArray[np.float64]:
    """``(3, 3)`` rows: screen right, screen up, and towards-camera, in world (Y-up)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    towards = np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    right = np.array([np.cos(a), 0.0, -np.sin(a)])
    up = np.cross(towards, right)
    return np.stack([right, up, towards])


def project(
    p: NDArray[np.floating], centre: NDArray[np.floating], basis: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Screen coordinates ``[..., 2]`` (metres) and depth ``[...]`` (larger is nearer) of
    world points ``p [..., 3]`` seen from a camera looking at ``centre`` (broadcasts)."""
    q = (np.asarray(p, dtype=np.float64) - centre) @ basis.T
    return q[..., :2], q[..., 2]


def _smooth(x: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Moving average over frames (edge-padded), so the camera glides instead of bobbing."""
    if window <= 1 or len(x) < 2:
        return x
    pad = np.pad(x, ((window // 2, window - 1 - window // 2), (0, 0)), mode="edge")
    kernel = np.ones(window) / window
    return np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(x.shape[1])], 1)


def _grid_segments(
    centre: NDArray[np.float64], floor: float, extent: float, step: float
) -> NDArray[np.float64]:
    """World-fixed floor grid lines ``(L, 2, 3)`` around ``centre`` (grid snapped to
    multiples of ``step`` so it stays put while the camera moves)."""
    lo = np.floor((centre[[0, 2]] - extent) / step) * step
    ticks_x = lo[0] + step * np.arange(int(2 * extent / step) + 2)
    ticks_z = lo[1] + step * np.arange(int(2 * extent / step) + 2)
    zx = np.array([ticks_z[0], ticks_z[-1]])
    xz = np.array([ticks_x[0], ticks_x[-1]])
    along_z = np.stack(
        [np.stack([np.full(2, x), np.full(2, floor), zx], -1) for x in ticks_x]
    )
    along_x = np.stack(
        [np.stack([xz, np.full(2, floor), np.full(2, z)], -1) for z in ticks_z]
    )
    return np.concatenate([along_z, along_x])


# --------------------------------------------------------------------------------------------
# Drawing


class _Figure:
    """One stick figure's artists on an axes, updated in place frame after frame."""

    def __init__(self, ax, n_bones: int, n_feet: int, width: float, zorder: int) -> None:
        from matplotlib.collections import LineCollection

        self.bones = LineCollection(
            list(np.zeros((n_bones, 2, 2))), linewidths=width, capstyle="round", zorder=zorder
        )
        ax.add_collection(self.bones)
        self.joints = ax.scatter(
            np.zeros(0), np.zeros(0), s=width * 3.0, c="#ffffff", zorder=zorder + 1,
            edgecolors="#30343a", linewidths=0.6,
        )
        self.feet = ax.scatter(
            np.zeros(n_feet), np.zeros(n_feet), s=width * 14, zorder=zorder + 2,
            edgecolors="#30343a", linewidths=0.8,
        )

    def update(
        self,
        seg: NDArray[np.float64],
        depth: NDArray[np.float64],
        colours: list[str],
        joints_xy: NDArray[np.float64],
        feet_xy: NDArray[np.float64],
        feet_colours: list[str],
    ) -> None:
        order = np.argsort(depth)  # far bones first, near bones on top
        self.bones.set_segments(list(seg[order]))
        self.bones.set_color([colours[i] for i in order])
        self.joints.set_offsets(joints_xy)
        self.feet.set_offsets(feet_xy if len(feet_xy) else np.zeros((0, 2)))
        if len(feet_colours):
            self.feet.set_facecolor(feet_colours)


def _setup_axes(ax, xlim: tuple[float, float], ylim: tuple[float, float]) -> None:
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_axis_off()


def _frame_layout(gpos: NDArray[np.float64]) -> tuple[float, float]:
    """Floor height and figure height (metres) of a clip."""
    # The floor of the lowest joint of each frame, by the project's one floor-level rule.
    floor = float(floor_levels(gpos[..., 1].min(axis=1)))
    height = float(np.percentile(gpos[..., 1].max(axis=1), 98.0) - floor)
    return floor, max(height, 0.5)


class _Scene:
    """Everything that does not change from frame to frame."""

    def __init__(
        self,
        motion: Motion,
        foot_joints: Sequence[int] | None,
        contacts: NDArray[np.bool_] | None,
        layout: tuple[float, float] | None = None,
    ) -> None:
        self.motion = motion
        self.gpos = np.asarray(motion.global_positions(), dtype=np.float64)
        self.floor, self.height = layout or _frame_layout(self.gpos)
        self.parents, self.children, sides = _bones(motion.skeleton)
        self.colours = [_COLOURS[s] for s in sides]
        self.feet = tuple(guess_foot_joints(motion.skeleton) if foot_joints is None
                          else foot_joints)
        if contacts is None:
            contacts = _contacts(self.gpos, motion.fps, self.feet)
        contacts = np.asarray(contacts, dtype=bool)
        if contacts.shape != (motion.num_frames, len(self.feet)):
            raise ValueError(
                f"contacts must have shape ({motion.num_frames}, {len(self.feet)}) "
                f"(frames, foot joints {self.feet}), got {contacts.shape}"
            )
        self.contacts = contacts
        self.basis = view_basis()
        drawn = np.unique(np.concatenate([self.parents, self.children]))
        self.drawn = drawn if len(drawn) else np.arange(motion.skeleton.num_joints)

    def pose(
        self, f: int, centre: NDArray[np.float64], colours: list[str] | None = None
    ) -> tuple:
        """Screen geometry of frame ``f``: bone segments, their depth, joint and foot points."""
        xy, depth = project(self.gpos[f], centre, self.basis)
        seg = np.stack([xy[self.parents], xy[self.children]], axis=1)
        bone_depth = 0.5 * (depth[self.parents] + depth[self.children])
        feet_c = [
            _COLOURS["contact"] if c else _COLOURS["foot"] for c in self.contacts[f]
        ]
        return seg, bone_depth, colours or self.colours, xy[self.drawn], xy[list(self.feet)], feet_c

    def shadow(self, f: int, centre: NDArray[np.float64]) -> NDArray[np.float64]:
        flat = self.gpos[f].copy()
        flat[:, 1] = self.floor
        xy, _ = project(flat, centre, self.basis)
        return np.stack([xy[self.parents], xy[self.children]], axis=1)


def _gif_frames(
    n_frames: int, fps: float, out_fps: float, keyframes: Sequence[int]
) -> NDArray[np.int64]:
    """Motion frames to show: evenly spaced at ``out_fps``, with the nearest one replaced by
    each keyframe so every keyframe is shown exactly."""
    step = max(fps / out_fps, 1.0)
    idx = np.unique(np.round(np.arange(0, n_frames - 1 + 1e-9, step)).astype(np.int64))
    if idx[-1] != n_frames - 1:
        idx = np.append(idx, n_frames - 1)
    for k in keyframes:
        idx[np.argmin(np.abs(idx - k))] = k
    return np.unique(idx)


def _render_gif(
    scenes: list[_Scene], labels: list[str], out: Path, keyframes: list[int], out_fps: float,
    size_px: tuple[int, int], title: str | None = None,
) -> int:
    """Animate ``scenes`` side by side, one ``size_px`` column each. The camera of every
    column follows the first scene's ground track, so differences in travel stay visible."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from PIL import Image, ImageDraw

    ref = scenes[0]
    motion = ref.motion
    n_cols = len(scenes)
    frames = _gif_frames(motion.num_frames, motion.fps, out_fps, keyframes)
    grounds = []
    for sc in scenes:
        root = sc.gpos[:, sc.motion.skeleton.root]
        grounds.append(np.column_stack([root[:, 0], np.full(len(root), sc.floor), root[:, 2]]))
    centres = _smooth(grounds[0], max(int(round(motion.fps)), 1))
    centres[:, 1] = ref.floor + 0.45 * ref.height

    dpi = 100
    w, h = size_px
    fig = Figure(figsize=(w * n_cols / dpi, h / dpi), dpi=dpi, facecolor="white")
    canvas = FigureCanvasAgg(fig)  # the Agg canvas, without touching pyplot's backend
    half_h = 0.62 * ref.height
    half_w = half_h * w / h

    cols = []
    for i, sc in enumerate(scenes):
        ax = fig.add_axes((i / n_cols, 0, 1 / n_cols, 1))
        _setup_axes(ax, (-half_w, half_w), (-half_h, half_h))
        grid = LineCollection([], colors=_COLOURS["grid"], linewidths=0.8, zorder=1)
        trail = LineCollection([], colors=_COLOURS["trail"], linewidths=1.5, zorder=2)
        shadow = LineCollection([], colors=_COLOURS["shadow"], linewidths=3.0, zorder=3,
                                capstyle="round")
        for c in (grid, trail, shadow):
            ax.add_collection(c)
        ghosts = [
            LineCollection(list(sc.shadow(k, centres[0])), colors=_COLOURS["ghost"],
                           linewidths=1.6, alpha=0.3, zorder=4)
            for k in keyframes
        ]
        for g in ghosts:
            ax.add_collection(g)
        figure = _Figure(ax, len(sc.parents), len(sc.feet), width=3.2, zorder=10)
        cols.append((grid, trail, shadow, ghosts, figure))
    # Text is stamped with PIL: matplotlib's glyph rendering would be half the frame time.
    font, bold = _fonts()
    keyset = set(keyframes)

    images = []
    for f in frames:
        c = centres[f]
        grid_xy = list(project(_grid_segments(c, ref.floor, 1.6 * half_w, 0.5), c, ref.basis)[0])
        is_key = int(f) in keyset
        for sc, ground, (grid, trail, shadow, ghosts, figure) in zip(
            scenes, grounds, cols, strict=True
        ):
            grid.set_segments(grid_xy)
            path_xy, _ = project(ground[: f + 1], c, sc.basis)
            trail.set_segments([path_xy] if len(path_xy) > 1 else [])
            shadow.set_segments(list(sc.shadow(f, c)))
            for g, k in zip(ghosts, keyframes, strict=True):
                seg, *_ = sc.pose(k, c)
                g.set_segments(seg)
            seg, depth, colours, jxy, fxy, fcol = sc.pose(
                f, c, [_COLOURS["key"]] * len(sc.parents) if is_key else None
            )
            figure.update(seg, depth, colours, jxy, fxy, fcol)
        canvas.draw()
        im = Image.frombuffer("RGBA", (w * n_cols, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
        im = im.convert("RGB")
        draw = ImageDraw.Draw(im)
        for i, label in enumerate(labels):
            x0 = i * w
            if i:
                draw.line((x0, 0, x0, h), fill="#c9ced4", width=1)
            draw.multiline_text((x0 + 8, 6),
                                f"{label[:48]}\nframe {f:>5d}  {f / motion.fps:6.2f} s",
                                font=font, fill="#30343a", spacing=2)
            if is_key:
                draw.text((x0 + w - 8, 6), "KEYFRAME", font=bold, fill=_COLOURS["key"],
                          anchor="ra")
        _legend(draw, font, size_px, bool(keyframes))
        if title:  # on white, as it may run across a column separator
            xy = (w * n_cols - 8, h - 18)
            draw.rectangle(draw.textbbox(xy, title[:80], font=font, anchor="ra"), fill="white")
            draw.text(xy, title[:80], font=font, fill="#30343a", anchor="ra")
        images.append(im)

    # Each GIF frame lasts the motion time until the next shown frame (GIF: 10 ms units).
    # Rounding the running total (not each frame) keeps the whole clip's duration exact.
    ends = np.append(frames[1:], frames[-1] + max(motion.fps / out_fps, 1.0)) / motion.fps
    ticks = np.round(ends * 100.0).astype(np.int64)  # centiseconds since the first frame
    durations = [max(int(d), 2) * 10 for d in np.diff(np.append(0, ticks))]
    palette = _palette(images)
    frames_p = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    with atomic_path(out) as tmp:
        frames_p[0].save(
            tmp, format="GIF", save_all=True, append_images=frames_p[1:], duration=durations,
            loop=0, optimize=False, disposal=1,
        )
    return len(frames_p)


def _legend(draw, font, size_px: tuple[int, int], keys: bool) -> None:
    """A one-line colour key along the bottom edge."""
    items = [("left", "left"), ("right", "right"), ("contact", "foot contact")]
    if keys:
        items.append(("key", "keyframe"))
    x, y = 8, size_px[1] - 18
    for colour, text in items:
        draw.ellipse((x, y + 3, x + 9, y + 12), fill=_COLOURS[colour], outline="#30343a")
        draw.text((x + 13, y), text, font=font, fill="#30343a")
        x += 13 + int(draw.textlength(text, font=font)) + 14


def _fonts() -> tuple:
    """PIL fonts for GIF captions: matplotlib's DejaVu files, PIL's default if missing."""
    from matplotlib import font_manager
    from PIL import ImageFont

    try:
        mono = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans Mono"),
                                     fallback_to_default=True)
        sans = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans",
                                                                 weight="bold"),
                                     fallback_to_default=True)
        return ImageFont.truetype(mono, 12), ImageFont.truetype(sans, 13)
    except OSError:
        return ImageFont.load_default(), ImageFont.load_default()


def _palette(images: list[Any]) -> Any:
    """One shared GIF palette: a few frames side by side plus a swatch of every colour we
    draw with, so small areas (gold keyframes, green contacts) keep their exact colour."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    picks = [images[i] for i in np.linspace(0, len(images) - 1, min(6, len(images))).astype(int)]
    w, h = picks[0].size
    swatch = np.array([to_rgb(c) for c in _COLOURS.values()] + [(1, 1, 1), (0.19, 0.2, 0.23)])
    sheet = Image.new("RGB", (w * len(picks), h + 16), "white")
    for i, im in enumerate(picks):
        sheet.paste(im, (i * w, 0))
    # Each swatch colour fills a generous block so median cut gives it its own entry.
    block = max(w * len(picks) // len(swatch), 1)
    strip = np.repeat((swatch * 255).astype(np.uint8)[None], 16, axis=0)
    sheet.paste(Image.fromarray(np.repeat(strip, block, axis=1)), (0, h))
    return sheet.quantize(colors=96, method=Image.Quantize.MEDIANCUT)


def _strip_frames(n_frames: int, keyframes: Sequence[int], n: int) -> NDArray[np.int64]:
    """``n`` evenly spaced frames (more if there are more keyframes), each keyframe replacing
    the nearest evenly spaced one."""
    n = min(max(n, len(set(keyframes))), n_frames)
    idx = np.round(np.linspace(0, n_frames - 1, n)).astype(np.int64)
    free = np.ones(len(idx), dtype=bool)
    for k in sorted(set(keyframes)):
        cand = np.flatnonzero(free)
        i = cand[np.argmin(np.abs(idx[cand] - k))]
        idx[i] = k
        free[i] = False
    return np.unique(idx)


def _render_png(
    scenes: list[_Scene], labels: list[str], out: Path, keyframes: list[int], n_poses: int,
    panel_px: tuple[int, int], title: str | None = None,
) -> int:
    """A strip of poses over time, one row per scene (stacked), every panel centred on the
    first scene's root at that frame (so a row that drifts away shows it)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    ref = scenes[0]
    motion = ref.motion
    frames = _strip_frames(motion.num_frames, keyframes, n_poses)
    n_rows, n_cols = len(scenes), len(frames)
    dpi = 100
    w, h = panel_px
    head = 24 if title else 0
    total_h = n_rows * h + head
    fig = Figure(figsize=(w * n_cols / dpi, total_h / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    half_h = 0.6 * ref.height
    half_w = half_h * w / h
    keyset = set(keyframes)
    root = ref.gpos[:, motion.skeleton.root]
    for r, (sc, label) in enumerate(zip(scenes, labels, strict=True)):
        y0 = (n_rows - 1 - r) * h / total_h
        for i, f in enumerate(frames):
            ax = fig.add_axes((i / n_cols, y0, 1.0 / n_cols, h / total_h))
            _setup_axes(ax, (-half_w, half_w), (-half_h * 0.92, half_h * 1.08))
            c = np.array([root[f, 0], ref.floor + 0.45 * ref.height, root[f, 2]])
            ground_c = np.array([root[f, 0], ref.floor, root[f, 2]])
            ax.add_collection(LineCollection(
                list(project(_grid_segments(ground_c, ref.floor, 0.75, 0.25), c, ref.basis)[0]),
                colors=_COLOURS["grid"], linewidths=0.7, zorder=1,
            ))
            ax.add_collection(LineCollection(list(sc.shadow(f, c)), colors=_COLOURS["shadow"],
                                             linewidths=2.5, capstyle="round", zorder=2))
            is_key = int(f) in keyset
            figure = _Figure(ax, len(sc.parents), len(sc.feet), width=2.6, zorder=10)
            figure.update(*sc.pose(
                f, c, [_COLOURS["key"]] * len(sc.parents) if is_key else None
            ))
            if r == n_rows - 1:  # times under the bottom row only
                ax.text(0.5, 0.02, f"{f / motion.fps:.2f} s", transform=ax.transAxes,
                        ha="center", va="bottom", fontsize=9, family="monospace",
                        color="#30343a")
            if is_key and r == 0:  # (top right when rows carry labels at the top left)
                x, ha = (0.96, "right") if any(labels) else (0.5, "center")
                ax.text(x, 0.97, "key", transform=ax.transAxes, ha=ha, va="top",
                        fontsize=9, weight="bold", color=_COLOURS["key"])
            if i == 0 and label:
                ax.text(0.04, 0.97, label, transform=ax.transAxes,
                        ha="left", va="top", fontsize=9, weight="bold", color="#30343a")
            if i:  # thin separators between panels
                ax.axvline(-half_w, color="#e4e7eb", linewidth=1.0)
        if r:  # and between rows
            y = (n_rows - r) * h / total_h
            fig.add_artist(Line2D([0, 1], [y, y], transform=fig.transFigure,
                                  color="#c9ced4", linewidth=1.0))
    if title:
        fig.text(6 / (w * n_cols), 1 - head / 2 / total_h, title, ha="left", va="center",
                 fontsize=10, family="monospace", color="#30343a")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    with atomic_path(out) as tmp:
        tmp.write_bytes(buf.getvalue())
    return len(frames)


def _check_out(out_path: str | os.PathLike[str]) -> Path:
    out = Path(out_path)
    if out.suffix.lower() not in (".gif", ".png"):
        raise ValueError(f"preview must be a .gif or .png file, got {out.name!r}")
    return out


def _check_keys(keyframes: Sequence[int], num_frames: int) -> list[int]:
    if num_frames == 0:
        raise ValueError("cannot preview a motion with no frames")
    keys = sorted({int(k) for k in keyframes})
    if any(not 0 <= k < num_frames for k in keys):
        raise ValueError(f"keyframes must be frame indices in [0, {num_frames}), got {keys}")
    return keys


def _render(
    scenes: list[_Scene], labels: list[str], out: Path, keys: list[int], fps: float | None,
    size: tuple[int, int] | None, poses: int, title: str | None,
) -> int:
    if out.suffix.lower() == ".gif":
        out_fps = min(float(fps or MAX_GIF_FPS), MAX_GIF_FPS, float(scenes[0].motion.fps))
        if out_fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        n = _render_gif(scenes, labels, out, keys, out_fps, size or (480, 400), title)
    else:
        n = _render_png(scenes, labels, out, keys, poses, size or (200, 340), title)
    log.debug("wrote %s (%d %s)", out, n, "frames" if out.suffix.lower() == ".gif" else "poses")
    return n


def render_preview(
    motion: Motion,
    out_path: str | os.PathLike[str],
    *,
    keyframes: Sequence[int] = (),
    contacts: NDArray[np.bool_] | None = None,
    fps: float | None = None,
    foot_joints: Sequence[int] | None = None,
    size: tuple[int, int] | None = None,
    poses: int = 8,
) -> int:
    """Draw ``motion`` to ``out_path`` (``.gif`` animation or ``.png`` strip), atomically.

    keyframes: frame indices to highlight. contacts: ``(F, len(foot_joints)) bool`` (default:
    detected from foot height and speed). fps: GIF frame rate (default and maximum 15).
    foot_joints: joint indices drawn as feet (default: ankles and toes found by name).
    size: GIF size in pixels (default 480x400) or one PNG panel's size (default 200x340).
    poses: number of poses in a PNG strip (at least one per keyframe).
    Returns the number of frames (GIF) or poses (PNG) drawn.
    """
    out = _check_out(out_path)
    keys = _check_keys(keyframes, motion.num_frames)
    scene = _Scene(motion, foot_joints, contacts)
    # The GIF is captioned with the clip's name; a single PNG strip has no row label.
    label = (motion.name or "motion") if out.suffix.lower() == ".gif" else ""
    return _render([scene], [label], out, keys, fps, size, poses, None)


def render_comparison(
    motions: Sequence[Motion],
    out_path: str | os.PathLike[str],
    *,
    labels: Sequence[str],
    keyframes: Sequence[int] = (),
    title: str | None = None,
    fps: float | None = None,
    foot_joints: Sequence[int] | None = None,
    size: tuple[int, int] | None = None,
    poses: int = 8,
) -> int:
    """Draw several motions of the same length in one picture, e.g. ground truth beside
    in-betweening results: a ``.gif`` with one column per motion, or a ``.png`` strip with
    one row per motion (the same frames in every row). Written atomically.

    The first motion is the reference: every column/panel's camera follows its ground
    track, and its floor level and height set the grid and the framing, so a motion that
    drifts, floats or sinks relative to it shows it. Feet are coloured by each motion's own
    contacts (detected). labels: one per motion (column/row titles). title: a caption (the
    PNG's header line, the GIF's bottom-right corner). keyframes, fps, foot_joints, size
    (one column's or one panel's size) and poses: as in :func:`render_preview`.
    Returns the number of GIF frames or PNG poses per motion.
    """
    out = _check_out(out_path)
    motions = list(motions)
    if not motions:
        raise ValueError("render_comparison needs at least one motion")
    if len(labels) != len(motions):
        raise ValueError(f"need one label per motion, got {len(labels)} for {len(motions)}")
    n, rate = motions[0].num_frames, motions[0].fps
    for m in motions[1:]:
        if m.num_frames != n or abs(m.fps - rate) > 1e-6 * rate:
            raise ValueError(f"motions differ in length or frame rate: {m.num_frames} frames at "
                             f"{m.fps:g} fps vs {n} at {rate:g}")
    keys = _check_keys(keyframes, n)
    ref = _Scene(motions[0], foot_joints, None)
    scenes = [ref] + [_Scene(m, foot_joints, None, layout=(ref.floor, ref.height))
                      for m in motions[1:]]
    return _render(scenes, [str(x) for x in labels], out, keys, fps, size, poses, title)
