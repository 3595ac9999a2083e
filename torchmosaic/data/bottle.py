"""Cap physics: bottle and cap definitions and the stick-slip thread friction model.

This file is the one source of truth for the cap-bottle interaction. The synthetic
demonstrator (:mod:`torchmosaic.data.synthesize`) integrates it directly, and the MuJoCo
scene (:mod:`torchmosaic.robot`) applies the same model on the cap hinge.

Units are SI throughout: torques in N·m, angles in rad, lengths in m, masses in kg.

Magnitudes and their sources (see also ``shared/reference/bottle-cap-physics.md``):

- Breakaway (removal) torques of hand-tightened closures span about 0.5-1.4 N·m for 28 mm
  caps (Vision Packaging closure torque chart) and 1.1-2.0 N·m for beverage caps (PETplanet
  Insider 09/2016 p. 45); 2 N·m is openable by 97.6 % of people aged 50-94 (Voorbij &
  Steenbekkers 2002, Appl. Ergon. 33:105). Our lubricated b1 breaks at 0.3 N·m, below
  that range, and the adhesive b4 at 3 N·m: both were calibrated so that the clustering
  reproduces the paper's Table 2 (docs/calibration.md lists every parameter as sourced
  or calibrated, and benchmarks/table2_sensitivity.py measures what changes without it).
- Kinetic friction is "a few times smaller than static" (paper, sec. 4.2.3); plastic on
  plastic mu_k/mu_s is about 0.58 (PP datasheet figures), and the seal breaks once, so the
  running torque is a further factor below the seal torque.
- After the first break the seal does not let go at once: the compressed liner and the
  tamper-evident bridges break after the thread, at "a lower bridge-break peak" (Mecmesin
  Orbis-TE application note), and b4's adhesive keeps dragging. ``seal_drag`` keeps that
  fraction of ``seal_torque - kinetic_torque`` over the first ``seal_release_angle`` of
  travel (~110 deg, about 0.8 mm of rise on the 2.7 mm pitch). No source gives either
  number: both were calibrated to reproduce Table 2 (without the drag, no seed of five
  does). This is what makes a first turning cycle (phase I) hard all along, not only at
  its first instant.
- Re-stiction at each restart after a regrasp: about 1.3 x kinetic, a reduced inverse of
  mu_k/mu_s = 0.58-0.69 for a short dwell (an estimate; no source measured it).
- Thread travel: 4-6 turning strokes of 90-120 deg (paper, sec. 4.1), about 500 deg in all.
- Cap diameters 20 / 28 / 38 / 60 mm (common closure sizes, e.g. PCO 1881 is 27.4 mm OD).
- Finger-cap friction: skin on smooth plastic mu_s about 0.5 (Veijgen et al.; Buchholz et
  al. 1988: vinyl 0.53), up to 0.8-1.0 for moist skin or a knurled cap (Derler & Gerhardt
  2012, Tribol. Lett. 45:1). We use 0.8 for the knurled caps.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchmosaic._resources import CONF_DIR

__all__ = [
    "Bottle",
    "Cap",
    "CAPS",
    "CapFriction",
    "BOTTLE_DIR",
    "load_bottle",
    "available_bottles",
    "slip_limit",
]

#: Where the bottle YAML files live (``conf/bottle/*.yaml``; see :mod:`torchmosaic._resources`).
BOTTLE_DIR = CONF_DIR / "bottle"


@dataclass
class Bottle:
    """Thread friction of one bottle; also the schema of the ``bottle`` config group.

    ``conf/bottle/*.yaml`` hold only the fields that differ from the defaults below (the
    required ones and the bottle's own), and the app's config holds one in its ``bottle``
    node, which the bottle task owns (b4 by default, :mod:`torchmosaic.tasks.bottle.config`). The checks run on construction (``__post_init__``) and again in
    :meth:`replace`; :func:`torchmosaic.config.validate` runs them on a composed config.

    Parameters
    ----------
    name : str
        Short id, ``"b1"`` ... ``"b6"``.
    seal_torque : float
        Torque (N·m) of the first static break (the seal breakaway).
    kinetic_torque : float
        Sliding friction torque (N·m) at the start of the thread.
    restiction_torque : float
        Break torque (N·m) at each restart after the seal has broken (re-stiction after a
        regrasp), between ``kinetic_torque`` and ``seal_torque``.
    open_angle : float
        Thread travel (rad) after which the cap is free and lifts off; 8.7 rad (about
        500 deg of thread, 4-6 strokes of 90-120 deg: paper sec. 4.1) for every bottle.
    kinetic_slope : float
        Relative change of the kinetic torque per radian of travel (angle dependence); the
        torque is ``kinetic_torque * max(0.2, 1 + kinetic_slope * angle)``.
    thread_pitch : float
        Axial rise of the cap per turn (m); 2.7 mm, the PCO 1881 pitch.
    description : str
        Free text.
    seal_drag : float
        Fraction of the seal's excess over kinetic friction (``seal_torque -
        kinetic_torque``) that keeps resisting after the first break, while the seal is
        still engaged: the compressed liner and the tamper-evident bridges, which break
        after the thread does, at "a lower bridge-break peak" (Mecmesin Orbis-TE note), or
        the adhesive of b4. 0 gives a seal that lets go at once. Unsourced: calibrated to
        reproduce Table 2 (docs/calibration.md).
    seal_release_angle : float
        Thread travel (rad) over which that drag is released, as ``1 - (angle / release)**3``
        (the liner decompresses and the bridges snap as the cap rises; ~110 deg, i.e. about
        0.8 mm of rise on a 2.7 mm pitch). Unsourced: calibrated to reproduce Table 2.
    seal_spread : float
        Half-width (N·m) of the seal's spread from one trial to the next: the bottle is
        re-tightened by hand before each demonstration "with the same scale of tightness"
        (paper sec. 4.1.2), without a torque meter, so the seal varies uniformly by up to
        ``+-min(seal_spread, seal_spread_share * seal_torque)`` [E]. The demonstrator and the
        robot evaluation both draw from it (:meth:`retightened`).
    seal_spread_share : float
        The largest relative half-width of that spread (0.35 = +-35 %).
    thread_spread : float
        Relative half-width of the uniform trial-to-trial factor on the thread friction
        (kinetic and restiction torques): lubricant or adhesive film, storage and
        temperature, +-8 % (Dulal et al. 2018).
    """

    name: str
    seal_torque: float
    kinetic_torque: float
    restiction_torque: float
    open_angle: float = 8.7
    kinetic_slope: float = 0.0
    thread_pitch: float = 0.0027  # PCO 1881 pitch, 2.7 mm
    description: str = ""
    seal_drag: float = 0.85
    seal_release_angle: float = 1.9
    seal_spread: float = 0.35
    seal_spread_share: float = 0.35
    thread_spread: float = 0.08

    def __post_init__(self) -> None:
        for key in ("seal_torque", "kinetic_torque", "restiction_torque", "open_angle",
                    "thread_pitch"):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(
                    f"bottle {self.name!r}: field {key!r} must be a positive finite number, "
                    f"got {value!r}; fix it in conf/bottle/{self.name}.yaml or the override"
                )
        if not (isinstance(self.seal_drag, (int, float)) and 0.0 <= self.seal_drag <= 1.0):
            raise ValueError(f"bottle {self.name!r}: field 'seal_drag' must be in [0, 1], "
                             f"got {self.seal_drag!r}")
        if not (isinstance(self.seal_release_angle, (int, float))
                and math.isfinite(self.seal_release_angle) and self.seal_release_angle > 0):
            raise ValueError(f"bottle {self.name!r}: field 'seal_release_angle' must be a "
                             f"positive number, got {self.seal_release_angle!r}")
        for key in ("seal_spread", "seal_spread_share", "thread_spread"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and 0.0 <= value < (
                    math.inf if key == "seal_spread" else 1.0)):
                raise ValueError(f"bottle {self.name!r}: field {key!r} must be >= 0"
                                 + ("" if key == "seal_spread" else " and < 1")
                                 + f", got {value!r}; fix it in conf/bottle/{self.name}.yaml "
                                 "or the override")
        if not self.kinetic_torque <= self.restiction_torque <= self.seal_torque:
            raise ValueError(
                f"bottle {self.name!r}: need kinetic_torque <= restiction_torque <= seal_torque, "
                f"got {self.kinetic_torque} / {self.restiction_torque} / {self.seal_torque}; "
                "static friction is never below kinetic friction"
            )

    def kinetic_at(self, angle: float) -> float:
        """Kinetic friction torque (N·m) at thread travel ``angle`` (rad); 0 once open."""
        if angle >= self.open_angle:
            return 0.0
        return self.kinetic_torque * max(0.2, 1.0 + self.kinetic_slope * max(angle, 0.0))

    def seal_drag_at(self, angle: float) -> float:
        """Drag (N·m) of the not yet released seal at travel ``angle`` (rad), after the break."""
        if self.seal_drag == 0.0 or angle >= self.seal_release_angle:
            return 0.0
        x = max(angle, 0.0) / self.seal_release_angle
        return self.seal_drag * (self.seal_torque - self.kinetic_torque) * (1.0 - x**3)

    def running_at(self, angle: float) -> float:
        """Sliding friction (N·m) once the seal has broken: kinetic plus the seal's drag."""
        if angle >= self.open_angle:
            return 0.0
        return self.kinetic_at(angle) + self.seal_drag_at(angle)

    def restart_at(self, angle: float) -> float:
        """Break torque (N·m) of a restart at ``angle`` after the seal has broken."""
        return self.restiction_torque + self.seal_drag_at(angle)

    def replace(self, **changes) -> Bottle:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def retightened(self, rng: np.random.Generator) -> tuple[Bottle, float, float]:
        """The bottle as re-tightened by hand for one trial (two draws from ``rng``).

        Returns
        -------
        bottle : Bottle
            The seal moved uniformly within ``seal_spread``/``seal_spread_share``, the
            thread friction scaled uniformly within ``1 +- thread_spread``.
        seal_scale, thread_scale : float
            The two factors.
        """
        half = min(self.seal_spread_share * self.seal_torque, self.seal_spread)
        tight = 1.0 + rng.uniform(-half, half) / self.seal_torque
        slick = rng.uniform(1.0 - self.thread_spread, 1.0 + self.thread_spread)
        bottle = self.replace(seal_torque=self.seal_torque * tight,
                              kinetic_torque=self.kinetic_torque * slick,
                              restiction_torque=self.restiction_torque * slick)
        return bottle, float(tight), float(slick)


@dataclass(frozen=True)
class Cap:
    """A cap size.

    Parameters
    ----------
    name : str
        ``"c1"`` ... ``"c4"``.
    radius : float
        Outer radius (m) where the fingers grip.
    mass : float
        Mass (kg) of the cap with its marker stick.
    finger_friction : float
        Finger-cap Coulomb friction coefficient.
    fingers : int
        Digits a person uses to grip it (2 on the smallest cap, up to 5 on the largest;
        paper sec. 4.1.2, Kinoshita et al. 1996).
    """

    name: str
    radius: float
    mass: float = 0.02
    finger_friction: float = 0.8
    fingers: int = 3

    @property
    def inertia(self) -> float:
        """Rotational inertia (kg·m²) about the bottle axis, as a thin ring plus the stick."""
        return self.mass * self.radius**2 + 2e-5


#: The paper's caps c1-c4, by increasing diameter (20 / 28 / 38 / 60 mm).
CAPS: dict[str, Cap] = {
    "c1": Cap("c1", radius=0.010, mass=0.010, fingers=2),
    "c2": Cap("c2", radius=0.014, mass=0.014, fingers=3),
    "c3": Cap("c3", radius=0.019, mass=0.020, fingers=4),
    "c4": Cap("c4", radius=0.030, mass=0.035, fingers=5),
}


def slip_limit(grip_force: float, cap: Cap) -> float:
    """Largest torque (N·m) the grip transmits before the fingers slip: mu * F * r."""
    return cap.finger_friction * grip_force * cap.radius


def available_bottles() -> list[str]:
    """Names of the bottles defined in ``conf/bottle/``."""
    return sorted(p.stem for p in BOTTLE_DIR.glob("*.yaml"))


def load_bottle(name_or_path: str | Path, **overrides) -> Bottle:
    """Load a bottle from ``conf/bottle/NAME.yaml`` (or a YAML path) without Hydra.

    Parameters
    ----------
    name_or_path : str or Path
        ``"b4"`` or a path to a YAML file with the :class:`Bottle` fields.
    **overrides
        Field values that replace those in the file, e.g. ``seal_torque=2.0``.
    """
    import yaml  # PyYAML ships with omegaconf

    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = BOTTLE_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        raise FileNotFoundError(
            f"no bottle file {path}; available bottles: {', '.join(available_bottles())}"
        )
    with open(path, encoding="utf-8") as handle:
        data = yaml.safe_load(handle) or {}
    data.pop("defaults", None)      # Hydra's defaults list: the schema, i.e. Bottle itself
    data.update(overrides)
    return bottle_from_dict(data, source=str(path))


def bottle_from_dict(data: dict, *, source: str = "<dict>") -> Bottle:
    """Build a :class:`Bottle` from a mapping, naming unknown or missing keys."""
    known = {f.name for f in dataclasses.fields(Bottle)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{source}: unknown bottle field(s) {unknown}; valid fields: {sorted(known)}")
    missing = [f.name for f in dataclasses.fields(Bottle)
               if f.default is dataclasses.MISSING and f.name not in data]
    if missing:
        raise ValueError(f"{source}: missing bottle field(s) {missing}")
    values = {k: (float(v) if k not in ("name", "description") else v) for k, v in data.items()}
    return Bottle(**values)


@dataclass
class CapFriction:
    """Stick-slip state of a cap on its thread (seal, kinetic friction, re-stiction).

    The cap is *stuck* until the torque transmitted to it exceeds the break torque: the
    seal torque the first time, the re-stiction torque at each later restart. While it
    slides, the thread resists with the kinetic torque of :meth:`Bottle.kinetic_at`. It
    sticks again when its velocity reaches zero and the transmitted torque is below the
    re-stiction torque. Past ``open_angle`` the thread is free.

    Integrating with :meth:`step` (explicit, 1-DOF) or applying :meth:`friction_torque` on
    a simulator's hinge gives the same law.

    Parameters
    ----------
    bottle : Bottle
    stick_velocity : float
        Speed (rad/s) below which a sliding cap with sub-break torque sticks again.
    """

    bottle: Bottle
    stick_velocity: float = 0.02
    seal_broken: bool = field(default=False, init=False)
    stuck: bool = field(default=True, init=False)
    breaks: int = field(default=0, init=False)

    def reset(self) -> None:
        """Back to a sealed, stuck cap."""
        self.seal_broken = False
        self.stuck = True
        self.breaks = 0

    def is_open(self, angle: float) -> bool:
        """Whether the thread has run out at travel ``angle`` (rad)."""
        return angle >= self.bottle.open_angle

    def break_torque(self, angle: float | None = None) -> float:
        """Torque (N·m) needed to start the cap moving from rest now (at travel ``angle``)."""
        if not self.seal_broken:
            return self.bottle.seal_torque
        if angle is None:
            return self.bottle.restiction_torque
        return self.bottle.restart_at(angle)

    def friction_torque(self, applied: float, velocity: float, angle: float) -> float:
        """Thread torque (N·m) on the cap, given the transmitted torque and the motion.

        Updates the stick/slip state. While stuck, it cancels ``applied`` exactly (a
        simulator should also hold the hinge velocity at zero); while sliding, it opposes
        the motion with the kinetic torque.

        Parameters
        ----------
        applied : float
            Torque (N·m) the hand transmits to the cap about the opening direction (+).
        velocity : float
            Cap angular velocity (rad/s), + opening.
        angle : float
            Thread travel so far (rad).
        """
        if self.is_open(angle):
            self.stuck = False
            return 0.0
        if self.stuck:
            if abs(applied) > self.break_torque(angle):
                self.stuck = False
                self.seal_broken = True
                self.breaks += 1
            else:
                return -applied
        kinetic = self.bottle.running_at(angle)
        if abs(velocity) < self.stick_velocity and abs(applied) <= self.bottle.restart_at(angle):
            self.stuck = True
            return -applied
        direction = math.copysign(1.0, velocity if velocity != 0.0 else applied)
        return -direction * kinetic

    def step(self, applied: float, angle: float, velocity: float, inertia: float,
             dt: float) -> tuple[float, float]:
        """Advance a free 1-DOF cap by ``dt`` under the transmitted torque ``applied``.

        Returns
        -------
        angle, velocity : float
            The new thread travel (rad) and angular velocity (rad/s).
        """
        friction = self.friction_torque(applied, velocity, angle)
        if self.stuck:
            return angle, 0.0
        new_velocity = velocity + dt * (applied + friction) / inertia
        if not self.is_open(angle) and velocity != 0.0 and new_velocity * velocity < 0.0:
            # friction cannot reverse the motion: the cap stops within this step
            new_velocity = 0.0
            if abs(applied) <= self.bottle.restart_at(angle):
                self.stuck = True
        return angle + dt * new_velocity, new_velocity
