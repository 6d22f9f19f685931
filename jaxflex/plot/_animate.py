"""Animations of simulated maneuvers: the deforming robot, its reference path, the time.

:func:`animate` turns a :class:`~jaxflex.Trajectory` into a
:class:`matplotlib.animation.FuncAnimation`; it shows inline in notebooks
(``IPython.display.HTML(anim.to_jshtml())``) and writes a GIF (Pillow) or an MP4
(ffmpeg, if installed). :func:`draw_robot` draws one configuration into an axes;
:func:`robot_geometry` gives the drawn points themselves.

Drawing convention: ``jaxflex/plot/_geometry.py`` (shared with the snapshot figure):
links are rigid chords plus their deflections magnified ``k`` times, chained root
to drawn tip; the factor is written on the drawing ("deflection ×k").

The geometry of every frame is computed once, in NumPy, from the public
:func:`jaxflex.mode_shape`; nothing is compiled. Frames are rendered by blitting
the moving artists over a once-drawn background, for files and for
``to_jshtml`` alike, so a 200-frame animation takes seconds, not minutes.
Positions in m, time in s.

This module imports the library; the library never imports it.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from .._checks import check_int, check_number, fail
from ._geometry import check_z as _check_z
from ._geometry import nice_factor as _nice_factor
from ._geometry import robot_geometry

#: Layouts of :func:`animate`: the whole maneuver in the inertial frame, a close-up
#: that travels with the platform centre, or both side by side.
VIEWS = ("both", "maneuver", "robot")

def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _rigid(robot, Y) -> np.ndarray:
    """Coordinates of the rigid robot (q = 0) at the outputs ``Y`` (T, p)."""
    Y = _np(Y)
    return np.concatenate([Y, np.zeros((Y.shape[0], robot.nq))], axis=1)


def draw_robot(robot, z, *, ax=None, magnification: float = 1.0, color="C0", label=None,
               lw: float = 2.0):
    """Draw one configuration: platform rectangle and links (deflections ×``magnification``).

    Args:
        robot: a :class:`~jaxflex.Robot`.
        z: coordinates, shape ``(n,)`` (m, rad).
        ax: matplotlib axes to draw into; default a new figure.
        magnification: deflection factor ``k >= 0`` about each link's rigid chord.
        color: matplotlib colour of the drawing.
        label: legend label of the links.
        lw: link line width, points.

    Returns:
        The matplotlib axes drawn into (equal aspect, axes in m).

    Raises:
        ValueError: ``z`` not one configuration of ``robot``, bad ``magnification``.
    """
    from matplotlib.patches import Polygon

    z = _np(z)
    if z.ndim != 1:
        raise ValueError(f"z has shape {z.shape}; expected ({robot.n},) (one configuration)")
    platform, links, _ = robot_geometry(robot, z, magnification)
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(5.0, 5.0), layout="constrained")
    ax.add_patch(Polygon(platform[0], closed=True, fc=color, alpha=0.25, ec=color, lw=1.5))
    chain = links[0].reshape(-1, 2)
    ax.plot(chain[:, 0], chain[:, 1], color=color, lw=lw, label=label, solid_capstyle="round")
    ax.plot(links[0, :, 0, 0], links[0, :, 0, 1], "o", color=color, ms=4)
    ax.plot(*links[0, -1, -1], "s", color=color, ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    return ax


def _frame_indices(count: int, every: int, max_frames: int) -> np.ndarray:
    idx = np.arange(0, count, every)
    if idx.size > max_frames:
        pick = np.unique(np.round(np.linspace(0, idx.size - 1, max_frames)).astype(int))
        idx = idx[pick]
    return idx


def _check_path(path, name: str = "path") -> tuple[Path, str] | None:
    """``(path, suffix)`` of a writable ``.gif``/``.mp4`` file name (None: no file)."""
    if path is None:
        return None
    p = Path(os.fspath(path))
    kind = p.suffix.lower()
    if kind not in (".gif", ".mp4"):
        raise ValueError(f"{name} = {str(p)!r}; expected a file name ending in .gif or .mp4")
    if kind == ".mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(
                f"{name} = {str(p)!r}; expected ffmpeg on PATH: writing MP4 needs ffmpeg "
                "(install it or write a .gif instead)"
            )
    parent = p.parent
    if not parent.is_dir():
        raise ValueError(f"{name} = {str(p)!r}; expected an existing folder "
                         f"({str(parent)!r} does not exist)")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"{name} = {str(p)!r}; expected a writable folder "
                         f"({str(parent)!r} is not writable)")
    return p, kind


class _CanvasFigure:
    """Stands in for the figure in a movie writer: its ``savefig`` hands over the
    pixels already blitted on the Agg canvas instead of redrawing the figure."""

    def __init__(self, fig):
        self._fig = fig

    def __getattr__(self, name):
        return getattr(self._fig, name)

    def savefig(self, fname, *, format=None, dpi=None, **kwargs):
        canvas = self._fig.canvas
        if kwargs or (dpi is not None and dpi != "figure" and float(dpi) != self._fig.dpi):
            return self._fig.savefig(fname, format=format, dpi=dpi, **kwargs)
        buf = canvas.buffer_rgba()
        if format == "rgba":
            fname.write(bytes(buf))
            return None
        from PIL import Image

        h, w = np.asarray(buf).shape[:2]
        image = Image.frombuffer("RGBA", (w, h), bytes(buf), "raw", "RGBA", 0, 1)
        fmt = (format or "png").lower()
        if fmt in ("jpg", "jpeg"):
            image.convert("RGB").save(fname, format="JPEG")
        elif fmt in ("png", "tiff", "tif", "webp"):
            image.save(fname, format="TIFF" if fmt == "tif" else fmt.upper())
        else:
            return self._fig.savefig(fname, format=format, dpi=dpi)
        return None


def _writer_classes():
    from matplotlib import animation
    from PIL import Image

    class GifWriter(animation.PillowWriter):
        """:class:`~matplotlib.animation.PillowWriter` with one palette for all frames:
        quantizing each frame on its own (Pillow's default) costs ~10x more and gives
        a larger file."""

        def finish(self):
            frames = [f.convert("RGB") for f in self._frames]
            w, h = frames[0].size
            picks = sorted({0, len(frames) // 2, len(frames) - 1})
            sample = Image.new("RGB", (w, h * len(picks)))
            for row, i in enumerate(picks):
                sample.paste(frames[i], (0, row * h))
            palette = sample.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
            frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
            frames[0].save(self.outfile, save_all=True, append_images=frames[1:],
                           duration=int(round(1000 / self.fps)), loop=0)

    class RobotAnimation(animation.FuncAnimation):
        """A :class:`~matplotlib.animation.FuncAnimation` whose ``save`` (and hence
        ``to_jshtml`` / ``to_html5_video``) blits each frame over a cached background
        instead of redrawing the whole figure."""

        def __init__(self, fig, func, frames, render, **kwargs):
            self._render = render
            self._n_frames = frames
            super().__init__(fig, func, frames=frames, **kwargs)

        def save(self, filename, writer=None, fps=None, dpi=None, codec=None, bitrate=None,
                 extra_args=None, metadata=None, extra_anim=None, savefig_kwargs=None, *,
                 progress_callback=None):
            import matplotlib as mpl

            fig = self._fig
            fast = (
                not extra_anim and not savefig_kwargs
                and (dpi is None or dpi == "figure" or float(dpi) == fig.dpi)
                and hasattr(fig.canvas, "copy_from_bbox")
                and hasattr(fig.canvas, "buffer_rgba")
            )
            if fast and (writer is None or isinstance(writer, str)):
                name = writer or mpl.rcParams["animation.writer"]
                cls = (animation.writers[name] if animation.writers.is_available(name)
                       else animation.PillowWriter)
                kwargs = dict(fps=fps or 1000.0 / self._interval, codec=codec,
                              bitrate=bitrate, metadata=metadata)
                if cls is animation.PillowWriter:
                    cls = GifWriter
                else:
                    kwargs["extra_args"] = extra_args
                writer = cls(**kwargs)
            if not (fast and isinstance(writer, animation.AbstractMovieWriter)):
                return super().save(
                    filename, writer=writer, fps=fps, dpi=dpi, codec=codec, bitrate=bitrate,
                    extra_args=extra_args, metadata=metadata, extra_anim=extra_anim,
                    savefig_kwargs=savefig_kwargs, progress_callback=progress_callback)
            self._draw_was_started = True  # rendered (to a file): no "never drawn" warning
            with writer.saving(_CanvasFigure(fig), filename, fig.dpi):
                for f in self._render():
                    writer.grab_frame()
                    if progress_callback is not None:
                        progress_callback(f, self._n_frames)
            return None

    return GifWriter, RobotAnimation


def animate(
    trajectory,
    robot,
    *,
    magnification: float | None = None,
    fps: float = 20,
    path=None,
    reference: bool = True,
    every: int = 1,
    max_frames: int = 200,
    view: str = "both",
    title: str | None = None,
    figsize=None,
    dpi: float = 80,
    progress=None,
):
    """Animate a simulated maneuver: the deforming robot, its reference path, the time.

    Each frame draws the platform rectangle and the links with their deflections
    magnified ``k`` times about the rigid chords (label "deflection ×k"), the paths
    travelled so far by the platform centre and by the end effector (payload), and
    the time stamp (with the active phase when the controller switches). With
    ``reference=True`` the reference paths of the platform centre and of the end
    effector (the rigid robot at ``y_ref``) are drawn dashed, and the rigid
    reference pose of the current time in grey.

    ``view`` picks the layout: ``"maneuver"``, the whole run in the inertial frame;
    ``"robot"``, a close-up that travels with the platform centre (axes are
    positions relative to the actual platform centre, so vibrations show); or
    ``"both"`` side by side (default).

    Args:
        trajectory: a single (not batched) :class:`~jaxflex.Trajectory`.
        robot: the :class:`~jaxflex.Robot` that produced it.
        magnification: deflection factor ``k >= 0``; default a round number (1, 2, 5,
            10, ...) that makes the largest drawn deflection about a quarter of the
            shortest link.
        fps: frames per second of the animation (playback speed), > 0.
        path: if given, write the animation there: ``*.gif`` (Pillow) or ``*.mp4``
            (ffmpeg; a ``ValueError`` if ffmpeg is not installed). Checked before
            anything is drawn.
        reference: draw the reference paths and the reference pose.
        every: use every ``every``-th saved time, >= 1.
        max_frames: at most this many frames (the saved times are thinned evenly
            beyond it; the time stamp shows each frame's exact time). Default 200.
        view: one of :data:`VIEWS`.
        title: figure title; default the robot's label.
        figsize: figure size, inches; default (10.4, 5.4) for ``"both"``, else (6, 6).
        dpi: resolution of the figure, of written files and of ``to_jshtml`` frames,
            dots per inch.
        progress: optional ``callback(frame, n_frames)`` while writing ``path``.

    Returns:
        The :class:`matplotlib.animation.FuncAnimation`. In a notebook show it with
        ``IPython.display.HTML(anim.to_jshtml())`` and close its figure
        (``plt.close(anim._fig)``, or ``plt.close("all")``) to avoid a second, static
        copy. Keep a reference to it while it plays in a window.

    Raises:
        ValueError: a batched or mis-sized trajectory, no finite state to draw,
            bad ``magnification``/``fps``/``every``/``max_frames``/``view``, a
            ``path`` with another suffix or in a missing folder, ``.mp4`` without
            ffmpeg.
    """
    ts, Z, target = _check_animate_args(trajectory, robot, fps, every, max_frames,
                                        magnification, view, dpi, path)
    frames = _frames(trajectory, robot, ts, Z, every, max_frames, magnification, reference)
    views = ("maneuver", "robot") if view == "both" else (view,)
    if figsize is None:
        figsize = (10.4, 5.4) if view == "both" else (6.0, 6.0)
    fig, update = _figure(frames, robot, views, figsize, dpi, title)

    # Place everything once, then freeze the layout: frames must not move the axes.
    update(0)
    fig.canvas.draw()
    fig.set_layout_engine("none")

    from matplotlib import animation

    GifWriter, RobotAnimation = _writer_classes()
    n_frames = len(frames.idx)
    result = RobotAnimation(fig, update, n_frames, _blitter(fig, update, n_frames),
                            interval=1000.0 / fps, blit=True, repeat=True)
    if target is not None:
        out, suffix = target
        writer = GifWriter(fps=fps) if suffix == ".gif" else animation.FFMpegWriter(fps=fps)
        result.save(str(out), writer=writer, progress_callback=progress)
    return result


# The steps of animate: the checks (_check_animate_args), the geometry of every frame
# (_frames), the figure and its per-frame update (_figure, _draw_view) and the blitted
# rendering (_blitter).


def _check_animate_args(trajectory, robot, fps, every, max_frames, magnification, view, dpi,
                        path):
    """``(ts, Z, target)`` of a checked :func:`animate` call; ``ValueError`` otherwise."""
    ts = _np(trajectory.ts)
    if ts.ndim != 1:
        raise ValueError(
            f"trajectory.ts has shape {ts.shape}; expected one run (T,): pick one sample of "
            "a batch first, e.g. jax.tree_util.tree_map(lambda x: x[i], batch)"
        )
    Z = _check_z(robot, trajectory.z, "trajectory.z")
    if Z.shape[0] != ts.shape[0]:
        raise ValueError(f"trajectory.z has {Z.shape[0]} rows; expected {ts.shape[0]} (ts)")
    check_number("fps", fps, 0, low_open=True, note="frames per second")
    check_int("every", every, 1)
    check_int("max_frames", max_frames, 1)
    if magnification is not None:
        check_number("magnification", magnification, 0)
    if view not in VIEWS:
        fail("view", view, f"one of {VIEWS}")
    check_number("dpi", dpi, 0, low_open=True, note="dots per inch")
    return ts, Z, _check_path(path)


@dataclasses.dataclass
class _Frames:
    """The drawn geometry of every frame of an animation (NumPy arrays, m)."""

    ts: np.ndarray  # saved times, s (T,)
    Z: np.ndarray  # saved coordinates (T, n)
    idx: np.ndarray  # the saved time of each frame (F,)
    k: float  # the deflection factor
    platform: np.ndarray  # platform outline per frame (F, 4, 2)
    links: np.ndarray  # drawn links per frame (F, N, points, 2)
    tip_path: np.ndarray  # the true end-effector path over the whole run (T, 2)
    base: np.ndarray  # platform centre of each frame (F, 2)
    t_switch: float  # NaN for a single-phase law
    Y_ref: np.ndarray | None = None  # reference outputs (T, p); None without reference
    ref_platform: np.ndarray | None = None
    ref_links: np.ndarray | None = None
    ref_tip_path: np.ndarray | None = None


def _frames(trajectory, robot, ts, Z, every, max_frames, magnification, reference) -> _Frames:
    """The geometry of every frame, with the automatic factor when ``magnification`` is None."""
    idx = _frame_indices(ts.size, int(every), int(max_frames))
    finite = np.all(np.isfinite(Z[idx]), axis=1)
    if not finite.any():
        raise ValueError("trajectory holds no finite state to draw (did the simulation fail?)")
    if magnification is None:
        _, _, worst = robot_geometry(robot, Z[idx][finite], 1.0)
        peak = float(worst.max())
        quarter = 0.25 * float(np.min(_np(robot.link_length)))
        magnification = _nice_factor(quarter / peak) if peak > 0 else 1.0
    k = float(magnification)
    platform, links, _ = robot_geometry(robot, Z[idx], k)
    _, true_links, _ = robot_geometry(robot, Z, 1.0, points=2)
    frames = _Frames(ts=ts, Z=Z, idx=idx, k=k, platform=platform, links=links,
                     tip_path=true_links[:, -1, -1], base=Z[idx, :2],
                     t_switch=float(np.asarray(getattr(trajectory, "t_switch", np.nan))))
    if reference:
        frames.Y_ref = _np(trajectory.y_ref)
        frames.ref_platform, frames.ref_links, _ = robot_geometry(
            robot, _rigid(robot, frames.Y_ref[idx]), 0.0)
        _, ref_all, _ = robot_geometry(robot, _rigid(robot, frames.Y_ref), 0.0, points=2)
        frames.ref_tip_path = ref_all[:, -1, -1]
    return frames


def _finite_rows(a):
    a = a.reshape(-1, 2)
    return a[np.all(np.isfinite(a), axis=1)]


def _square(cloud, pad):
    """Equal x and y limits around the points ``cloud`` (K, 2), ``pad`` m beyond them."""
    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    half = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1]) + pad
    mid = 0.5 * (lo + hi)
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


def _figure(fr: _Frames, robot, views, figsize, dpi, title):
    """The figure with one axes per view, and ``update(f)``: draw frame ``f``, return the
    animated artists."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(views), figsize=figsize, dpi=dpi, layout="constrained",
                             squeeze=False)
    fig.suptitle(title if title is not None else robot.label, fontsize="medium")
    animated = []

    def anim(artist):
        artist.set_animated(True)
        animated.append(artist)
        return artist

    updaters = [(_draw_view(ax, fr, kind, len(views), anim), kind == "robot")
                for ax, kind in zip(axes[0], views)]
    reference = fr.Y_ref is not None
    N = robot.n_links

    def update(f):
        j = fr.idx[f]
        links = fr.links
        for art, relative in updaters:
            o = fr.base[f] if relative else np.zeros(2)
            art["patch"].set_xy(fr.platform[f] - o)
            chain = links[f].reshape(-1, 2) - o
            art["arm"].set_data(chain[:, 0], chain[:, 1])
            art["joints"].set_data(links[f, :, 0, 0] - o[0], links[f, :, 0, 1] - o[1])
            art["effector"].set_data([links[f, -1, -1, 0] - o[0]], [links[f, -1, -1, 1] - o[1]])
            art["trail_base"].set_data(fr.Z[: j + 1, 0] - o[0], fr.Z[: j + 1, 1] - o[1])
            art["trail_tip"].set_data(fr.tip_path[: j + 1, 0] - o[0],
                                      fr.tip_path[: j + 1, 1] - o[1])
            if reference:
                art["ref_patch"].set_xy(fr.ref_platform[f] - o)
                ref = fr.ref_links[f].reshape(N * fr.ref_links.shape[2], 2) - o
                art["ref_arm"].set_data(ref[:, 0], ref[:, 1])
                if relative:
                    art["ref_base"].set_data(fr.Y_ref[:, 0] - o[0], fr.Y_ref[:, 1] - o[1])
                    art["ref_tip"].set_data(fr.ref_tip_path[:, 0] - o[0],
                                            fr.ref_tip_path[:, 1] - o[1])
            if "stamp" in art:
                text = f"t = {fr.ts[j]:6.2f} s"
                if np.isfinite(fr.t_switch):
                    text += "\n" + ("inverse control" if fr.ts[j] < fr.t_switch
                                    else "stabilizer on")
                art["stamp"].set_text(text)
        return animated

    return fig, update


def _draw_view(ax, fr: _Frames, kind, n_views, anim) -> dict:
    """Set up ``ax`` for the view ``kind``: limits, labels, the static reference paths, and
    the animated artists (made with ``anim``), returned by name."""
    from matplotlib.patches import Polygon

    relative = kind == "robot"
    reference = fr.Y_ref is not None
    k = fr.k
    if relative:
        base = fr.base
        rel = [fr.platform - base[:, None], fr.links - base[:, None, None]]
        if reference:
            rel += [fr.ref_platform - base[:, None], fr.ref_links - base[:, None, None]]
        xlim, ylim = _square(np.concatenate([_finite_rows(r) for r in rel]), 0.25)
        ax.set_xlabel("x − x0(t), m")
        ax.set_ylabel("y − y0(t), m")
        ax.set_title("close-up, moving with the platform", fontsize="small")
    else:
        clouds = [fr.platform, fr.links, fr.tip_path]
        if reference:
            clouds += [fr.ref_platform, fr.ref_links, fr.ref_tip_path, fr.Y_ref[:, :2]]
        cloud = np.concatenate([_finite_rows(c) for c in clouds])
        span = float(np.ptp(cloud, axis=0).max())
        xlim, ylim = _square(cloud, 0.04 * span + 0.1)
        ax.set_xlabel("x, m")
        ax.set_ylabel("y, m")
        ax.set_title("maneuver, inertial frame", fontsize="small")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.3)
    ax.text(0.02, 0.98, f"deflection ×{k:g}", transform=ax.transAxes, va="top",
            ha="left", fontsize="small",
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    art = {}
    if reference:
        style = dict(lw=0.9, color="0.5")
        if relative:  # the reference paths move in this frame: animated
            art["ref_base"] = anim(ax.plot([], [], ls="--", **style)[0])
            art["ref_tip"] = anim(ax.plot([], [], ls=":", **style)[0])
        else:
            ax.plot(fr.Y_ref[:, 0], fr.Y_ref[:, 1], ls="--", label="reference path (platform)",
                    **style)
            ax.plot(fr.ref_tip_path[:, 0], fr.ref_tip_path[:, 1], ls=":",
                    label="reference path (end effector)", **style)
        art["ref_patch"] = anim(ax.add_patch(Polygon(
            fr.ref_platform[0], closed=True, fill=False, ec="0.6", lw=0.8, ls="--")))
        art["ref_arm"] = anim(ax.plot([], [], color="0.6", lw=1.0, ls="--",
                                      label="reference pose (rigid)")[0])
    art["trail_base"] = anim(ax.plot([], [], color="C0", lw=1.0, alpha=0.7,
                                     label="platform path")[0])
    art["trail_tip"] = anim(ax.plot([], [], color="C3", lw=1.0, alpha=0.7,
                                    label="end effector path")[0])
    art["patch"] = anim(ax.add_patch(Polygon(fr.platform[0], closed=True, fc="C0",
                                             alpha=0.3, ec="C0", lw=1.5)))
    art["arm"] = anim(ax.plot([], [], color="C0", lw=2.2, solid_capstyle="round",
                              label=f"links (deflection ×{k:g})")[0])
    art["joints"] = anim(ax.plot([], [], "o", color="C0", ms=4)[0])
    art["effector"] = anim(ax.plot([], [], "s", color="C3", ms=6)[0])
    if not relative or n_views == 1:
        art["stamp"] = anim(ax.text(
            0.98, 0.98, "", transform=ax.transAxes, va="top", ha="right",
            fontsize="small", family="monospace",
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9)))
    if not relative:
        ax.legend(loc="lower right", fontsize="x-small", framealpha=0.85)
    return art


def _blitter(fig, update, n_frames):
    """``render()``: yield each frame number after blitting that frame onto the canvas."""

    def render():
        canvas = fig.canvas
        canvas.draw()  # the background: animated artists are left out
        background = canvas.copy_from_bbox(fig.bbox)
        try:
            for f in range(n_frames):
                canvas.restore_region(background)
                for artist in update(f):
                    fig.draw_artist(artist)
                yield f
        finally:
            update(0)

    return render
