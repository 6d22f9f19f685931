"""Robot parameters: an immutable pytree (``equinox.Module``), docs/model.md §1, §4, §5.

Every float that anyone may tune, perturb or differentiate (masses, inertia,
lengths, stiffness, stations, damping) is an array leaf; only what fixes shapes
(number of links and modes, actuator kinds and the link each acts on) is static.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np

from ._checks import check_finite, check_int, check_positive, check_shape, is_concrete, show
from ._custom_types import Array, Float, f64

_KINDS = ("point", "patch")


class Actuator(eqx.Module):
    """One link actuator (docs/model.md §4).

    Attributes:
        link: index of the link it acts on, 0-based (0 = the link at the shoulder).
        kind: ``"point"`` — a pure moment at station ``end`` (a reaction-wheel-type
            torquer), acting on the link's rotation and modes; ``"patch"`` — a
            piezo pair between ``start < end``, acting on the modes only.
        start: patch start station, m from the link root (ignored for ``point``;
            give the same value as ``end`` or leave it out).
        end: point station, or patch end station, m from the link root.
    """

    link: int = eqx.field(static=True)
    kind: str = eqx.field(static=True)
    start: float
    end: float

    def __init__(self, link: int, kind: str = "point", start: float | None = None,
                 end: float | None = None, *, station: float | None = None):
        if kind not in _KINDS:
            raise ValueError(f"Actuator.kind = {kind!r}; expected one of {_KINDS}")
        if station is not None:
            if end is not None:
                raise ValueError("Actuator: give either `station` or `end`, not both")
            end = station
        if end is None:
            raise ValueError(f"Actuator(link={link}, kind={kind!r}) needs a station (`end`)")
        if start is None:
            if kind == "patch":
                raise ValueError(f"Actuator(link={link}, kind='patch') needs `start` and `end`")
            start = end
        self.link = int(link)
        self.kind = kind
        self.start = start
        self.end = end



class Robot(eqx.Module):
    """A free-flying platform carrying a chain of flexible links (docs/model.md §1–§5).

    Build one with :meth:`Robot.make` (any number of links and modes) or the presets
    :meth:`Robot.paper` / :meth:`Robot.paper_printed`. Change a field with
    ``eqx.tree_at``. All lengths in m, masses in kg, inertia in kg m², EI in N m².

    Attributes:
        platform_mass: ``m0``, kg.
        platform_inertia: ``J0`` about the platform centre of mass, kg m².
        platform_size: half-sides ``(a, b)`` of the rectangular platform, m (drawing).
        shoulder: shoulder position ``d`` in platform axes, m, shape (2,).
        link_mass: ``m_i`` per link, kg, shape (N,).
        link_length: ``l_i`` per link, m, shape (N,).
        EI: bending stiffness per link, N m², shape (N,).
        hub_mass: point mass at the root of each link (joint hardware), kg, (N,).
        damping_ratio: modal damping ratio per link (0 = none), shape (N,).
        payload_mass: ``m_p`` at the tip of the last link, kg.
        actuator_start, actuator_end: stations of the link actuators, m, shape (s,).
        n_modes: assumed modes per link ``n_e`` (static; 0 = rigid links).
        actuator_link, actuator_kind: the link (0-based) and kind of each actuator.
        label: a human-readable name.
    """

    platform_mass: Float[Array, ""] = eqx.field(converter=f64)
    platform_inertia: Float[Array, ""] = eqx.field(converter=f64)
    platform_size: Float[Array, " 2"] = eqx.field(converter=f64)
    shoulder: Float[Array, " 2"] = eqx.field(converter=f64)
    link_mass: Float[Array, " N"] = eqx.field(converter=f64)
    link_length: Float[Array, " N"] = eqx.field(converter=f64)
    EI: Float[Array, " N"] = eqx.field(converter=f64)
    hub_mass: Float[Array, " N"] = eqx.field(converter=f64)
    damping_ratio: Float[Array, " N"] = eqx.field(converter=f64)
    payload_mass: Float[Array, ""] = eqx.field(converter=f64)
    actuator_start: Float[Array, " s"] = eqx.field(converter=f64)
    actuator_end: Float[Array, " s"] = eqx.field(converter=f64)
    n_modes: int = eqx.field(static=True)
    actuator_link: tuple[int, ...] = eqx.field(static=True)
    actuator_kind: tuple[str, ...] = eqx.field(static=True)
    label: str = eqx.field(static=True, default="custom")

    def __check_init__(self):
        validate_robot(self)

    # ------------------------------------------------------------------ sizes
    @property
    def n_links(self) -> int:
        """Number of links ``N``."""
        return int(np.shape(self.link_length)[-1])

    @property
    def n_actuators(self) -> int:
        """Number of link actuators ``s``."""
        return len(self.actuator_link)

    @property
    def p(self) -> int:
        """Number of rigid coordinates = outputs = rigid inputs, ``3 + N``."""
        return 3 + self.n_links

    @property
    def nq(self) -> int:
        """Number of modal coordinates ``N n_e``."""
        return self.n_links * self.n_modes

    @property
    def n(self) -> int:
        """Number of generalized coordinates ``3 + N + N n_e``."""
        return self.p + self.nq

    @property
    def m(self) -> int:
        """Number of inputs ``3 + N + s``."""
        return self.p + self.n_actuators

    def theta_index(self, link: int) -> int:
        """Index in ``z`` of the absolute angle of link ``link`` (0-based)."""
        return 3 + link

    def q_slice(self, link: int) -> slice:
        """Slice of ``z`` holding the modal coordinates of link ``link`` (0-based)."""
        start = self.p + link * self.n_modes
        return slice(start, start + self.n_modes)

    # ----------------------------------------------------------- constructors
    @classmethod
    def make(
        cls,
        n_links: int = 2,
        n_modes: int = 2,
        *,
        platform_mass=10.0,
        platform_inertia=None,
        platform_size=(0.5, 0.5),
        shoulder=None,
        link_mass=1.0,
        link_length=1.0,
        EI=60.0,
        payload_mass=0.2,
        hub_mass=0.0,
        damping_ratio=0.0,
        actuators: str | Sequence[Actuator] = "default",
        label: str = "custom",
    ) -> Robot:
        """General constructor: ``n_links >= 1`` links, ``n_modes >= 0`` modes each.

        Per-link parameters accept a scalar (same for every link) or a length-N
        sequence. ``platform_inertia`` defaults to the uniform rectangle
        ``m0 (a² + b²) / 3``; ``shoulder`` defaults to ``(a, 0)``. ``actuators``
        is ``"default"`` (point torquers at ``l/2`` and ``l`` of every link, the
        paper's layout), ``"none"``, or a sequence of :class:`Actuator`.

        Raises:
            ValueError: a field has the wrong shape or an invalid value.
        """
        n_links = check_int("n_links", n_links, 1)
        n_modes = check_int("n_modes", n_modes, 0)

        def per_link(name, value):
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim == 0:
                arr = np.full(n_links, float(arr))
            if arr.shape != (n_links,):
                raise ValueError(
                    f"{name} has shape {arr.shape}; expected a scalar or shape ({n_links},)"
                )
            return arr

        lengths = per_link("link_length", link_length)
        size = np.asarray(platform_size, dtype=np.float64)
        check_shape("platform_size", size, (2,))
        check_positive("platform_size", size)
        check_positive("platform_mass", platform_mass)
        if platform_inertia is None:
            platform_inertia = float(platform_mass) * float(size @ size) / 3.0
        if shoulder is None:
            shoulder = (float(size[0]), 0.0)
        if isinstance(actuators, str):
            if actuators == "default":
                check_positive("link_length", lengths)
                actuators = [
                    Actuator(i, "point", end=float(frac * lengths[i]))
                    for i in range(n_links)
                    for frac in (0.5, 1.0)
                ]
            elif actuators == "none":
                actuators = []
            else:
                raise ValueError(
                    f"actuators = {actuators!r}; expected 'default', 'none' or a list of Actuator"
                )
        actuators = list(actuators)
        for k, act in enumerate(actuators):
            if not isinstance(act, Actuator):
                raise ValueError(f"actuators[{k}] = {act!r}; expected a jaxflex.Actuator")
            if not 0 <= act.link < n_links:
                raise ValueError(
                    f"actuators[{k}].link = {act.link}; expected 0 <= link < n_links = {n_links}"
                )
        return cls(
            platform_mass=platform_mass,
            platform_inertia=platform_inertia,
            platform_size=size,
            shoulder=shoulder,
            link_mass=per_link("link_mass", link_mass),
            link_length=lengths,
            EI=per_link("EI", EI),
            hub_mass=per_link("hub_mass", hub_mass),
            damping_ratio=per_link("damping_ratio", damping_ratio),
            payload_mass=payload_mass,
            actuator_start=np.array([a.start for a in actuators], dtype=np.float64),
            actuator_end=np.array([a.end for a in actuators], dtype=np.float64),
            n_modes=n_modes,
            actuator_link=tuple(a.link for a in actuators),
            actuator_kind=tuple(a.kind for a in actuators),
            label=label,
        )

    @classmethod
    def paper(cls, n_links: int = 2, n_modes: int = 2, **overrides) -> Robot:
        """The paper's robot with the CALIBRATED stiffness EI = 60 N m² (docs/model.md §5).

        ``m0 = 10`` kg, platform half-sides 0.5 m, shoulder ``(0.5, 0)``, links
        ``l = 1`` m and ``m = 1`` kg, payload 0.2 kg, two point torquers per link
        at ``l/2`` and ``l``. EI = 60 reproduces the flexible frequencies implied by
        the paper's closed-loop eigenvalue tables to within 2%; the printed value
        is in :meth:`paper_printed`. ``n_modes = 0`` gives the rigid robot.
        """
        kwargs = dict(EI=60.0, label="paper (calibrated EI = 60 N m^2)")
        kwargs.update(overrides)
        return cls.make(n_links, n_modes, **kwargs)

    @classmethod
    def paper_printed(cls, n_links: int = 2, n_modes: int = 2, **overrides) -> Robot:
        """The paper's robot with the stiffness AS PRINTED, EI = 120 N m² (docs/model.md §5)."""
        kwargs = dict(EI=120.0, label="paper (printed EI = 120 N m^2)")
        kwargs.update(overrides)
        return cls.make(n_links, n_modes, **kwargs)


def validate_robot(robot: Robot) -> None:
    """Raise ``ValueError`` naming the field if ``robot`` has an invalid shape or value.

    Values are checked only when concrete (outside jit); shapes always.
    """
    n_links = robot.n_links
    for names, shape in ((("platform_mass", "platform_inertia", "payload_mass"), ()),
                         (("platform_size", "shoulder"), (2,)),
                         (("link_mass", "link_length", "EI", "hub_mass", "damping_ratio"),
                          (n_links,))):
        for name in names:
            check_shape(name, getattr(robot, name), shape)
    s = len(robot.actuator_link)
    if len(robot.actuator_kind) != s or np.shape(robot.actuator_start) != (s,) or np.shape(
        robot.actuator_end
    ) != (s,):
        raise ValueError(
            f"actuator fields disagree: {s} links, {len(robot.actuator_kind)} kinds, "
            f"start {np.shape(robot.actuator_start)}, end {np.shape(robot.actuator_end)}"
        )
    for k, kind in enumerate(robot.actuator_kind):
        if kind not in _KINDS:
            raise ValueError(f"actuator_kind[{k}] = {kind!r}; expected one of {_KINDS}")
    check_int("n_modes", robot.n_modes, 0)

    check_positive("platform_mass", robot.platform_mass)
    check_positive("platform_inertia", robot.platform_inertia)
    check_positive("platform_size", robot.platform_size)
    check_finite("shoulder", robot.shoulder)
    check_positive("link_mass", robot.link_mass)
    check_positive("link_length", robot.link_length)
    check_positive("EI", robot.EI)
    check_positive("hub_mass", robot.hub_mass, allow_zero=True)
    check_positive("damping_ratio", robot.damping_ratio, allow_zero=True)
    check_positive("payload_mass", robot.payload_mass, allow_zero=True)
    check_finite("actuator_start", robot.actuator_start)
    check_finite("actuator_end", robot.actuator_end)
    if not all(
        is_concrete(x) for x in (robot.link_length, robot.actuator_start, robot.actuator_end)
    ):
        return
    lengths = np.asarray(robot.link_length)
    start, end = np.asarray(robot.actuator_start), np.asarray(robot.actuator_end)
    for k, (link, kind) in enumerate(zip(robot.actuator_link, robot.actuator_kind)):
        if not 0 <= link < n_links:
            raise ValueError(
                f"actuator_link[{k}] = {link}; expected 0 <= link < n_links = {n_links}"
            )
        length = lengths[link]
        for name, value in (("actuator_end", end[k]), ("actuator_start", start[k])):
            if not 0.0 <= value <= length:
                raise ValueError(
                    f"{name}[{k}] = {show(value)} m is outside link {link} "
                    f"(expected 0 <= station <= l = {show(length)} m)"
                )
        if kind == "patch" and not start[k] < end[k]:
            raise ValueError(
                f"patch actuator {k}: actuator_start = {show(start[k])} m must be < "
                f"actuator_end = {show(end[k])} m"
            )
        if kind == "point" and start[k] != end[k]:
            raise ValueError(
                f"point actuator {k}: actuator_start = {show(start[k])} m must equal "
                f"actuator_end = {show(end[k])} m (a point torquer has one station)"
            )
