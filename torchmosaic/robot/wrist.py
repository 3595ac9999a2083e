"""The wrist's cap-torque controller: Algorithm 2 line 16's compensation, at the physics rate.

The inverse models command a torque on the cap in the units of the demonstrations, where the
F/T sensor under the bottle measured it. A person's hand weighs nothing about the cap axis
(about 1e-3 kg·m²), but the iiwa's joint 7 carries its reflected rotor inertia (armature
1.162 kg·m², ``assets/iiwa14.xml``): a torque that turned the person's hand barely moves it.
Line 16 ("add compensational torque to tau_t") is where the robot pays for its own dynamics.
:class:`CapTorqueController` runs between the 100 Hz control ticks, at every physics step
(a real iiwa's torque interface runs at 1 kHz), and sees only joint 7's encoder and the F/T
reading. It has two modes:

- **held** (the cap does not give): the F/T sensor reads what the arm applies, so the arm
  applies the command plus an integral of the F/T error (``tau_ft -> tau_c``), and the
  joint's viscous damping;
- **turning** (the cap gives: the wrist turns, or the F/T reads less than the arm applies):
  the wrist renders a light hand, ``I_h * alpha = tau_c - tau_ft + b_h * max(w* - w, 0)``:
  the arm adds its own inertia times that acceleration (joint 7 + hand + armature, read from
  the MuJoCo model, :meth:`~torchmosaic.robot.scene.Scene.wrist_dynamics`) and its damping.
  Braking never reverses the wrist, and the speed stays under joint 7's limit.

The last term is the rendered hand's own damping ``b_h`` (``WristGains.rendered_damping``,
0 here; the robot's ``robot.rendered_damping`` gives it the demonstrator's 0.12) about the speed ``w*`` the policy plans (for a MOSAIC mixer, its desired next state
``s*_{t+1}``, learned from the demonstrations' motion). It is what the F/T sensor cannot
teach. While a cap slides, its thread friction is Coulomb friction, whatever the speed, so
the demonstrations' torque is the friction and carries no speed; a person's forearm sets
the speed with its own impedance about the motion it plans (the demonstrator's
``wrist_damping``). A torque command equal to the friction leaves a rendered inertia's speed
undetermined, and the cap creeps. The term only pushes a cap that lags the plan: it never
brakes one, so a plan that ends short of the cycle angle cannot hold the wrist there.

The F/T error never feeds an acceleration while the cap is held: against a rigid seal, a
light rendered inertia behind a sampled force loop is unstable (its loop gain is
``I_wrist / I_h * dt`` per step), so the held mode only integrates the error slowly.
The gravity/Coriolis torques (``qfrc_bias``) that the arm adds elsewhere keep the arm where it
is; they are not this compensation.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CapTorqueController", "WristGains"]


@dataclass(frozen=True)
class WristGains:
    """Settings of :class:`CapTorqueController`.

    Parameters
    ----------
    rendered_inertia : float
        Inertia (kg·m²) the wrist renders about the cap axis while the cap turns: the
        demonstrator's hand, 1e-3 (de Leva 1996 segment tables, an estimate).
    integral_gain : float
        Gain (1/s) of the F/T error integral while the cap is held.
    integral_limit : float
        Bound (N·m) of that integral.
    turn_speed : float
        Wrist speed (rad/s) above which the cap counts as turning.
    hold_speed : float
        Speed (rad/s) below which a turning cap counts as held again.
    give_torque, give_share : float
        The cap gives when the F/T reads more than ``max(give_torque, give_share * |u|)``
        below the torque ``u`` the arm applied a step before.
    stop_time : float
        Shortest time (s) in which the rendered hand may brake to rest or reach
        ``max_speed``.
    max_speed : float
        Wrist speed limit (rad/s): joint 7's 2.356 rad/s, less a margin.
    rendered_damping : float
        Damping (N·m·s/rad) of the rendered hand about the planned speed while the cap turns
        (0: none, the paper's wrist). The demonstrator's forearm has 0.12
        (:class:`~torchmosaic.data.synthesize.Demonstrator`).
    """

    rendered_inertia: float = 1.0e-3
    integral_gain: float = 40.0
    integral_limit: float = 0.5
    turn_speed: float = 0.01
    hold_speed: float = 0.005
    give_torque: float = 0.01
    give_share: float = 0.1
    stop_time: float = 0.02
    max_speed: float = 2.2
    rendered_damping: float = 0.0


class CapTorqueController:
    """Cap-axis torque the arm applies so that the cap receives the commanded torque.

    Parameters
    ----------
    inertia : float
        The wrist's own inertia (kg·m²) about the cap axis.
    damping : float
        Its viscous damping (N·m·s/rad).
    dt : float
        Physics timestep (s): :meth:`__call__` runs once per step.
    gains : WristGains
    """

    def __init__(self, inertia: float, damping: float, dt: float,
                 gains: WristGains | None = None) -> None:
        self.inertia, self.damping, self.dt = float(inertia), float(damping), float(dt)
        self.gains = gains or WristGains()
        self.reset()

    def reset(self) -> None:
        """A held cap, no integral (start of a turning phase)."""
        self.turning = False
        self.integral = 0.0
        self.applied = 0.0

    def __call__(self, command: float, speed: float, ft_torque: float,
                 planned_speed: float = 0.0) -> float:
        """The cap-axis torque (N·m) to apply in the next physics step.

        Parameters
        ----------
        command : float
            Commanded cap torque (N·m), + opening.
        speed : float
            Measured wrist speed about the cap axis (rad/s), + opening.
        ft_torque : float
            Measured F/T torque (N·m), + opening.
        planned_speed : float
            The speed (rad/s, + opening) the policy plans for the cap; it acts only with
            ``rendered_damping`` and only while the cap turns.
        """
        g = self.gains
        self.turning = speed > (g.hold_speed if self.turning else g.turn_speed)
        if self.turning:
            drive = command - ft_torque
            if planned_speed > speed:              # the hand's impedance about its plan
                drive += g.rendered_damping * (planned_speed - speed)
            acceleration = drive / g.rendered_inertia                  # the light hand
            low = -max(speed, 0.0) / g.stop_time                       # brake to rest, no further
            high = (g.max_speed - speed) / g.stop_time
            acceleration = min(max(acceleration, low), high)
            applied = command + self.inertia * acceleration + self.damping * speed
        else:
            self.integral += g.integral_gain * self.dt * (command - ft_torque)
            self.integral = min(max(self.integral, -g.integral_limit), g.integral_limit)
            applied = command + self.integral + self.damping * speed
        self.applied = applied
        return applied
