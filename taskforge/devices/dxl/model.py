"""Physics model of a Dynamixel MX-64AT under current (torque) control.

A brushed DC motor behind a 200:1 gearbox, seen from the output shaft (all torques, speeds,
inertias and constants below are output-side quantities):

* **Current loop.** The servo's current loop tracks the goal current (clamped to the hardware
  current limit) instantly; the motor's electrical time constant (well under 1 ms for a small
  coreless motor; ROBOTIS lists a Maxon motor, assumed ironless) is far below the 10 ms
  read-write cycle. The loop cannot apply more than the supply
  allows at the present back-EMF: the current is limited to ``(V - Ke w) / R`` when driving
  CCW and ``(-V - Ke w) / R`` when driving CW, so the speed saturates near the no-load speed and
  the stall current at 12 V is ``V / R`` = 4.1 A.
* **Mechanics.** ``J dw/dt = Kt i - b w - Tc sgn(w)``, with Coulomb friction ``Tc`` while moving
  and a stiction band at rest: the shaft stays at exactly ``w = 0`` while the motor torque is at
  most the static (breakaway) friction ``Ts >= Tc``. The shaft carries only the horn: no external
  load and no gravity torque.
* **Thermal.** One lumped node (the temperature the servo reports): the loss power ``P`` heats it
  toward ``ambient + Rth P`` with a first-order time constant. ``P`` is the energy dissipated
  inside the case during the step (integrated exactly along the trajectory, divided by ``dt``):
  copper and driver loss ``R i^2``; gear-efficiency loss ``(Ke - Kt) |i w|`` (the part of the
  converted power that never reaches the shaft, since ``Kt < Ke``); friction loss
  ``(Tc + b |w|) |w|``. Not included: the controller's stand-by consumption (fold it into
  ``ambient_c`` if wanted), iron losses (negligible for a coreless motor), the copper resistance's
  temperature coefficient, and any effect of temperature on the dynamics.

Integration: between events the equations are linear with constant coefficients, so each piece is
integrated exactly (one ``exp``); the events (the shaft reaching zero speed, where friction flips
or the shaft sticks, and the speed crossing the current-limit/voltage-limit switch point) are
located exactly (one ``log``). The result is exact for a goal current held constant over ``dt``
(zero-order hold), hence stable and independent of how a time span is split into steps, for any
``dt``. Deterministic, plain floats.

Sources and estimates. From the ROBOTIS e-Manual (MX-64T/R/AT): gear ratio 200:1; stall torque
6.0 N m at 12 V and 4.1 A (7.3 N m at 14.8 V, 5.2 A); no-load speed 63 rpm at 12 V (78 rpm at
14.8 V); goal torque 4.5 mA per unit up to 1023. Derived from those: the torque constant, the
terminal resistance and the back-EMF constant. **Estimates** (not published by ROBOTIS): the
no-load current, the split of no-load friction into Coulomb and viscous parts, the static
friction, the reflected inertia (taken from a public system identification, see
``MX64Params.inertia_kg_m2``), and all thermal constants. Identified MX-64 parameters in the Rhoban
BAM project (Duclusaud et al. 2024, arXiv:2410.08650; github.com/Rhoban/bam, params/mx64) were
used as a cross-check: kt 1.60-1.66 N m/A, R 2.3-3.9 ohm, armature 0.011-0.012 kg m^2, viscous
0.012-0.025 N m s/rad, load-independent friction 0-0.09 N m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_exp = math.exp
_log = math.log
_expm1 = math.expm1

# e-Manual figures at its 12 V operating point.
_SUPPLY_V = 12.0
_STALL_TORQUE_NM = 6.0
_STALL_CURRENT_A = 4.1
_NO_LOAD_SPEED_RAD_S = 63.0 * 2.0 * math.pi / 60.0  # 63 rpm = 6.597 rad/s
# Estimate: the no-load current is not published. The e-Manual's two operating points
# (63 rpm at 12 V, 78 rpm at 14.8 V) put the resistive drop R I0 between 0 and ~0.5 V
# (rounding of the rpm figures), i.e. I0 in 0..0.18 A; BAM's identified friction needs about
# 0.1 A at 63 rpm. 0.1 A, i.e. 0.146 N m of friction at the no-load speed.
_NO_LOAD_CURRENT_A = 0.10
_TORQUE_CONSTANT = _STALL_TORQUE_NM / _STALL_CURRENT_A  # 1.463 N m/A
_RESISTANCE = _SUPPLY_V / _STALL_CURRENT_A  # 2.927 ohm
_COULOMB_NM = 0.030


@dataclass(frozen=True)
class MX64Params:
    """Physical constants of one MX-64AT, output-shaft side, SI units unless the name says."""

    gear_ratio: float = 200.0
    """e-Manual: 200:1. Informational (every other constant is already output-side)."""

    supply_voltage_v: float = _SUPPLY_V
    """12 V: the e-Manual's rated operating point (recommended 12 V, range 10-14.8 V)."""

    stall_torque_nm: float = _STALL_TORQUE_NM
    """e-Manual: 6.0 N m at 12 V, 4.1 A. ``load`` is expressed as a fraction of it."""

    stall_current_a: float = _STALL_CURRENT_A
    """e-Manual: 4.1 A at 12 V (stall)."""

    no_load_speed_rad_s: float = _NO_LOAD_SPEED_RAD_S
    """e-Manual: 63 rpm at 12 V = 6.597 rad/s. Informational (the model reproduces it)."""

    torque_constant_nm_per_a: float = _TORQUE_CONSTANT
    """6.0 N m / 4.1 A = 1.463 N m/A (e-Manual stall point), output side. It already contains
    the gearbox efficiency under load; BAM's identified 1.60-1.66 N m/A (a single constant for
    torque and back-EMF) lies between it and the back-EMF constant below."""

    winding_resistance_ohm: float = _RESISTANCE
    """12 V / 4.1 A = 2.927 ohm: terminal resistance seen by the supply at stall (winding, brushes,
    driver transistors, wiring); BAM identified 2.3-3.9 ohm."""

    back_emf_v_s_per_rad: float = (
        _SUPPLY_V - _RESISTANCE * _NO_LOAD_CURRENT_A
    ) / _NO_LOAD_SPEED_RAD_S
    """(12 V - R I0) / 6.597 rad/s = 1.775 V s/rad (output side): the no-load speed at 12 V with
    the estimated no-load current I0 = 0.1 A. Kt / Ke = 0.82 is the implied gear efficiency."""

    inertia_kg_m2: float = 0.012
    """Rotor + gear train reflected through 200:1 (N^2 J_rotor dominates) plus the horn (an
    aluminium horn, ~5e-7 kg m^2, negligible). 0.012 kg m^2 is BAM's identified MX-64 armature
    (0.0110-0.0123 kg m^2 over its models); it implies a rotor of ~3 g cm^2, plausible for a
    ~20 mm coreless motor. Estimate (identification, not a datasheet figure)."""

    viscous_friction_nm_s_per_rad: float = (
        _TORQUE_CONSTANT * _NO_LOAD_CURRENT_A - _COULOMB_NM
    ) / _NO_LOAD_SPEED_RAD_S
    """(Kt I0 - Tc) / w_nl = 0.0177 N m s/rad, so that the friction at the no-load speed equals
    the no-load torque Kt I0 = 0.146 N m. BAM identified 0.012-0.025. Estimate."""

    coulomb_friction_nm: float = _COULOMB_NM
    """Kinetic (Coulomb) friction while moving: 0.030 N m, i.e. 20 mA of motor current. Estimate:
    must be well below 50 mA (0.073 N m) because the study's DXL-Tracker moves the horn with
    +-50 mA; BAM's load-independent friction fits span 0-0.09 N m (the larger values lump in
    load-dependent friction of a loaded pendulum)."""

    static_friction_nm: float = 0.040
    """Static (breakaway) friction: at rest the shaft moves only if |Kt i| exceeds it (27 mA).
    Estimate: Coulomb x 1.33 (gear trains show a breakaway peak; BAM's Stribeck terms)."""

    current_limit_ma: float = 1023 * 4.5
    """Hardware limit of the commanded current: Goal Torque saturates at 1023 units of 4.5 mA
    (Protocol 1.0 control table) = 4603.5 mA. Beyond the 12 V stall current, so near zero speed
    the supply (V / R = 4.1 A), not this limit, is what binds."""

    thermal_resistance_c_per_w: float = 25.0
    """Steady-state rise of the reported temperature per watt of loss. Estimate: a small
    coreless motor alone is ~30-40 K/W winding-to-air; inside the servo some heat spreads into
    the gear train and case. With 25 K/W, the continuous load ROBOTIS recommends (about 1/5 of
    the stall torque: 0.82 A, 2 W) settles near 75 C at 25 C ambient, just under the default
    80 C temperature limit, consistent with that recommendation."""

    thermal_time_constant_s: float = 600.0
    """First-order time constant: 10 minutes. Estimate: heat capacity ~24 J/K (motor and gears
    of a 126 g servo coupled to the sensor) x 25 K/W. Holding the 12 V stall current (49 W)
    reaches the 80 C limit in about half a minute."""

    ambient_c: float = 25.0
    """Ambient (room) temperature: assumption. Also the default start temperature."""

    def __post_init__(self) -> None:
        positive = (
            "supply_voltage_v",
            "stall_torque_nm",
            "torque_constant_nm_per_a",
            "winding_resistance_ohm",
            "back_emf_v_s_per_rad",
            "inertia_kg_m2",
            "viscous_friction_nm_s_per_rad",
            "thermal_time_constant_s",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"MX64Params.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.coulomb_friction_nm <= self.static_friction_nm:
            raise ValueError("MX64Params needs 0 <= coulomb_friction_nm <= static_friction_nm")
        if not self.current_limit_ma >= 0.0 or not self.thermal_resistance_c_per_w >= 0.0:
            raise ValueError("MX64Params current_limit_ma and thermal_resistance must be >= 0")


_DEFAULT_PARAMS = MX64Params()


class MX64Model:
    """State and dynamics of one MX-64AT in current control (see the module docstring).

    State attributes are plain floats, read (and, for ``voltage_v`` and ``torque_enabled``,
    written) directly by simulators. ``position_rad`` is continuous (unwrapped), CCW positive;
    positive current drives CCW.
    """

    __slots__ = (
        "_c",
        "current_ma",
        "load",
        "params",
        "position_rad",
        "temperature_c",
        "torque_enabled",
        "velocity_rad_s",
        "voltage_v",
    )

    def __init__(
        self,
        params: MX64Params | None = None,
        *,
        position_rad: float = 0.0,
        velocity_rad_s: float = 0.0,
        temperature_c: float | None = None,
    ) -> None:
        p = _DEFAULT_PARAMS if params is None else params
        self.params = p
        self.position_rad = float(position_rad)
        self.velocity_rad_s = float(velocity_rad_s)
        self.current_ma = 0.0
        self.temperature_c = p.ambient_c if temperature_c is None else float(temperature_c)
        self.voltage_v = p.supply_voltage_v
        self.load = 0.0
        self.torque_enabled = True
        kt = p.torque_constant_nm_per_a
        ke = p.back_emf_v_s_per_rad
        r = p.winding_resistance_ohm
        b = p.viscous_friction_nm_s_per_rad
        # Constants unpacked once per step (one attribute read instead of a dozen).
        self._c = (
            kt,
            ke,
            r,
            b,
            b + kt * ke / r,  # damping in the voltage-limited regime
            ke / r,  # current lost per rad/s of back-EMF in the voltage-limited regime
            ke - kt if ke > kt else 0.0,  # gear-efficiency loss per unit of current x speed
            p.coulomb_friction_nm,
            p.static_friction_nm,
            1.0 / p.inertia_kg_m2,
            p.current_limit_ma * 0.001,
            p.thermal_resistance_c_per_w,
            1.0 / p.thermal_time_constant_s,
            p.ambient_c,
            1.0 / p.stall_torque_nm,
        )

    def copy(self) -> MX64Model:
        new = MX64Model.__new__(MX64Model)
        for name in MX64Model.__slots__:
            setattr(new, name, getattr(self, name))
        return new

    def __repr__(self) -> str:
        return (
            f"MX64Model(position_rad={self.position_rad!r}, velocity_rad_s={self.velocity_rad_s!r},"
            f" current_ma={self.current_ma!r}, temperature_c={self.temperature_c!r},"
            f" torque_enabled={self.torque_enabled!r})"
        )

    def step(self, goal_current_ma: float, dt: float) -> None:
        """Advance by ``dt`` seconds with the goal current held constant (zero-order hold)."""
        if not dt > 0.0:
            if dt == 0.0:
                return
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        kt, ke, r, b, bv, g, gl, tc, ts, jinv, ilim, rth, itau, amb, istall = self._c
        v = self.voltage_v
        if self.torque_enabled:
            ig = goal_current_ma * 0.001
            if ig > ilim:
                ig = ilim
            elif ig < -ilim:
                ig = -ilim
        else:
            ig = 0.0
        w = self.velocity_rad_s
        x = self.position_rad
        t = dt

        # Switch speed between the current-limited (goal tracked) and voltage-limited regimes:
        # driving CCW (ig > 0) the supply binds for w > wsw, driving CW for w < wsw. In the
        # voltage-limited regime the current is iv - g w (iv = +-V/R, g = Ke/R).
        if ig > 0.0:
            wsw = (v - r * ig) / ke
            volt = w > wsw
            iv = v / r
        elif ig < 0.0:
            wsw = (-v - r * ig) / ke
            volt = w < wsw
            iv = -v / r
        else:
            wsw = 0.0
            volt = False
            iv = 0.0
        av = kt * iv
        ati = kt * ig
        heat = 0.0  # energy dissipated in the servo over the step (J)

        for _ in range(8):  # pieces; at most 4 occur (zero-speed and regime events)
            if w == 0.0:
                # At rest: stuck while the motor torque is within the static friction.
                tm = av if volt else ati
                if -ts <= tm <= ts:
                    i0 = iv if volt else ig
                    heat += r * i0 * i0 * t
                    break
                s = 1.0 if tm > 0.0 else -1.0
            else:
                s = 1.0 if w > 0.0 else -1.0
            # Piece: dw/dt = (a - c w) / J, exact solution w(u) = wss + d exp(-k u).
            if volt:
                c = bv
                a = av - s * tc
            else:
                c = b
                a = ati - s * tc
            wss = a / c
            k = c * jinv
            d = w - wss
            e = _exp(-k * t)
            wend = wss + d * e
            # Events inside the piece: zero speed (friction flips or the shaft sticks) and the
            # regime switch speed; the trajectory is monotone, so the nearer level comes first.
            level = None
            stop = False
            if s * wend < 0.0:
                level = 0.0
                stop = True
            if ig != 0.0:
                # Regime switch: the piece ends on the other regime's side of wsw (it starts on
                # its own side or on wsw itself, e.g. after a flip or from rest at wsw = 0).
                past = wend - wsw if ig > 0.0 else wsw - wend
                if (past < 0.0 if volt else past > 0.0) and (
                    level is None or abs(wsw - w) < abs(w)
                ):
                    level = wsw
                    stop = False
            if level is not None:
                ratio = (level - wss) / d  # exp(-k u) at the event, in (0, 1)
                if ratio > 0.0:
                    e = ratio
                    u = -_log(ratio) / k
                    if u > t:
                        u = t
                else:  # rounding: the level is at (or past) the piece's end
                    level = None
            if level is None:
                u = t
            # Integrals over the piece: of w (displacement) and of w^2 (losses).
            i1 = (1.0 - e) / k
            dx = wss * u + d * i1
            w2 = wss * wss * u + 2.0 * wss * d * i1 + d * d * (1.0 - e * e) * 0.5 / k
            if volt:  # i = iv - g w
                cu = iv * iv * u - 2.0 * iv * g * dx + g * g * w2
                pw = iv * dx - g * w2
            else:
                cu = ig * ig * u
                pw = ig * dx
            heat += r * cu + s * tc * dx + b * w2 + gl * (pw if pw > 0.0 else -pw)
            x += dx
            if level is None:
                w = wend
                break
            t -= u
            if stop:
                w = 0.0
                if ig > 0.0:
                    volt = wsw < 0.0
                elif ig < 0.0:
                    volt = wsw > 0.0
            else:
                w = wsw
                volt = not volt

        self.position_rad = x
        self.velocity_rad_s = w

        if ig > 0.0:
            hi = (v - ke * w) / r
            i = ig if ig < hi else hi
        elif ig < 0.0:
            lo = (-v - ke * w) / r
            i = ig if ig > lo else lo
        else:
            i = 0.0
        self.current_ma = i * 1000.0
        self.load = kt * i * istall

        # Thermal node, driven by the step's mean loss power.
        target = amb + rth * heat / dt
        temp = self.temperature_c
        self.temperature_c = temp - (target - temp) * _expm1(-dt * itau)
