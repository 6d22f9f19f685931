"""Animation (jaxflex/plot/_animate.py) and the ``jaxflex animate`` command.

Most tests animate a synthetic trajectory (a prescribed free vibration), so nothing
is compiled; one slow test runs the command end to end on a 1 s maneuver.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

import jaxflex as jf  # noqa: E402
from jaxflex.cli import main  # noqa: E402
from jaxflex.plot._animate import animate, robot_geometry  # noqa: E402

#: Tip-amplitude of the synthetic vibration, m; the automatic magnification should
#: draw the largest deflection at about a quarter link (0.25 m): 0.25 / 0.01 -> x20.
AMPLITUDE = 0.01


@pytest.fixture(scope="module")
def robot():
    return jf.Robot.paper()


def synthetic(robot, n_save=41, t_final=4.0, t_switch=2.0):
    """A Trajectory whose links vibrate in their first mode (tip amplitude AMPLITUDE)."""
    ts = np.linspace(0.0, t_final, n_save)
    y0 = np.array([5.0, -10.0, math.radians(60), math.radians(45), math.radians(90)])
    y1 = np.zeros(robot.p)
    s = np.clip(ts / t_final, 0, 1)[:, None]
    y = y0 + (y1 - y0) * s
    q = np.zeros((n_save, robot.nq))
    q[:, 0::robot.n_modes] = 0.5 * AMPLITUDE * np.cos(2 * np.pi * 1.5 * ts)[:, None]  # |Phi(l)| = 2
    z = np.concatenate([y, q], axis=1)
    zero = lambda *shape: jnp.zeros(shape)  # noqa: E731
    return jf.Trajectory(
        ts=jnp.asarray(ts), z=jnp.asarray(z), zd=zero(n_save, robot.n), xs=zero(n_save, robot.p),
        u=zero(n_save, robot.m), y=jnp.asarray(y), y_ref=jnp.asarray(y),
        tip_deflection=zero(n_save, robot.n_links), cost=jnp.zeros(()),
        status=jnp.zeros((), int), num_steps=jnp.zeros((), int),
        num_rejected=jnp.zeros((), int), t_switch=jnp.asarray(t_switch),
    )


def _texts(fig) -> str:
    return " | ".join(t.get_text() for ax in fig.axes for t in ax.texts)


def test_gif_written_with_frames_and_label(robot, tmp_path):
    traj = synthetic(robot)
    out = tmp_path / "maneuver.gif"
    anim = animate(traj, robot, path=out, every=2, max_frames=12, fps=10)
    with Image.open(out) as im:
        assert im.n_frames == 12  # 21 saved times (every 2nd of 41) thinned to 12
        assert im.size == (832, 432)  # figsize (10.4, 5.4) at 80 dpi
        assert im.info["duration"] == 100  # 10 fps
    texts = _texts(anim._fig)
    assert "deflection ×20" in texts  # automatic: a quarter link over a 0.01 m deflection
    assert "t =   0.00 s" in texts  # the time stamp (reset to frame 0 after writing)
    plt.close(anim._fig)


def test_explicit_magnification_single_view_and_html(robot):
    traj = synthetic(robot, n_save=9)
    anim = animate(traj, robot, magnification=3, view="robot", reference=False)
    assert "deflection ×3" in _texts(anim._fig)
    html = anim.to_jshtml()
    assert html.count("data:image/png;base64") == 9  # every saved time is a frame
    plt.close(anim._fig)


def test_geometry_is_arm_points_at_true_scale(robot):
    z = np.asarray(synthetic(robot).z[7])
    _, links, worst = robot_geometry(robot, z, 1.0, points=25)
    np.testing.assert_allclose(links[0], np.asarray(jf.arm_points(robot, z, 25)), atol=1e-12)
    assert worst[0] == pytest.approx(AMPLITUDE * abs(math.cos(2 * np.pi * 1.5 * 0.7)), rel=1e-9)
    # magnified about the chord: the drawn tip offset from the chord is k times the true one
    _, big, _ = robot_geometry(robot, z, 5.0, points=25)
    th = z[3]
    nrm = np.array([-math.sin(th), math.cos(th)])
    assert (big[0, 0, -1] - big[0, 0, 0]) @ nrm == pytest.approx(
        5 * (links[0, 0, -1] - links[0, 0, 0]) @ nrm, rel=1e-12)


def test_snapshot_figure_draws_arm_points_and_picks_the_same_factor(robot):
    """The snapshot figure and the animation share one geometry: at ``magnification=1``
    its link lines are :func:`jaxflex.arm_points`, and its automatic factor is the
    animation's (a quarter link over the largest deflection: x20 here)."""
    traj = synthetic(robot)
    times = [0.4, 0.7]
    fig = jf.plot.plot_snapshots(robot, traj, times=times, magnification=1.0, path=False)
    links = [ln.get_xydata() for ln in fig.axes[0].lines if len(ln.get_xydata()) == 25]
    want = [np.asarray(jf.arm_points(robot, traj.z[int(round(t / 0.1))], 25))[i]
            for t in times for i in range(robot.n_links)]
    assert len(links) == len(want)
    for got, ref in zip(links, want):
        np.testing.assert_allclose(got, ref, atol=1e-12)
    plt.close(fig)
    fig = jf.plot.plot_snapshots(robot, traj)
    assert "magnified x20" in _texts(fig)
    plt.close(fig)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(path="movie.avi"), "ending in .gif or .mp4"),
        (dict(path="/no/such/folder/a.gif"), "does not exist"),
        (dict(magnification=-1.0), "magnification"),
        (dict(fps=0), "fps"),
        (dict(every=0), "every"),
        (dict(max_frames=0), "max_frames"),
        (dict(view="side"), "view"),
    ],
)
def test_bad_arguments(robot, kwargs, match):
    with pytest.raises(ValueError, match=match):
        animate(synthetic(robot, n_save=5), robot, **kwargs)


def test_mp4_without_ffmpeg_is_a_clear_error(robot, tmp_path):
    from matplotlib import animation

    if animation.writers.is_available("ffmpeg"):
        pytest.skip("ffmpeg is installed here")
    with pytest.raises(ValueError, match="needs ffmpeg"):
        animate(synthetic(robot, n_save=5), robot, path=tmp_path / "a.mp4")


def test_batched_or_mismatched_trajectory(robot):
    traj = synthetic(robot, n_save=5)
    batched = jax.tree_util.tree_map(lambda v: jnp.stack([v, v]), traj)
    with pytest.raises(ValueError, match="one run"):
        animate(batched, robot)
    with pytest.raises(ValueError, match="expected"):
        animate(traj, jf.Robot.paper(n_links=3))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--magnification", "-1"], "--magnification"),
        (["--out", "a.png"], "--out"),
        (["--t-final", "0"], "--t-final"),
        (["--t-switch", "30"], "--t-switch"),
        (["--fps", "0"], "--fps"),
        (["--max-frames", "0"], "--max-frames"),
    ],
)
def test_cli_mistakes_exit_2_with_one_line(argv, match, capsys):
    assert main(["animate", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err and "Traceback" not in err


def test_cli_help_states_units_and_defaults(capsys):
    assert main(["animate", "--help"]) == 0  # --help exits 0, as a return code
    text = " ".join(capsys.readouterr().out.split())
    for piece in ("simulated horizon, s (default: 20)", "EI = 120 N m^2",
                  "(default: maneuver.gif)", "switching time of the stabilizer, s"):
        assert piece in text


@pytest.mark.slow
def test_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "run.gif"
    code = main(["animate", "--t-final", "1", "--max-frames", "6", "--out", str(out),
                 "--stabilizer", "none", "--quiet"])
    assert code == 0
    with Image.open(out) as im:
        assert im.n_frames == 6
    assert "wrote" in capsys.readouterr().out
