"""The loading stages: settling, servo consolidation to the vertical stress, and shear.

Settling lets the packing come to rest under gravity; consolidation servoes
the top cap to the target stress and holds it there; shear moves the bottom cap
along the path (monotonic, cyclic, circle, oval, figure-8) at the strain rate,
drained (the servo holds the vertical stress) or at constant volume, with the
rings free or driven.
"""

from __future__ import annotations

import math

import numpy as np

from tdem.apparatus import rings as ring_motion
from tdem.lifecycle.stages import Run, Servo, Stage, ball_positions, cap_state, log_fraction

class SettleStage(Stage):
    """Gravity on; done when the mean unbalanced-force ratio is below `ratio`. The top cap keeps the
    stage's servo stress throughout (0: held still), so it stays on the specimen as it settles."""

    PROGRESS = ("ratio", "servo", "min_stress")

    def setup(self, run: Run) -> None:
        super().setup(run)
        run.sim.control.gravity = tuple(float(g) for g in run.sim.model.gravity)
        run.sim.control.rings_free = False
        run.specimen.set_top_velocity(run.sim, 0.0)
        self.ratio = math.inf
        self.servo = Servo(run.config.servo)
        self.min_stress = math.inf  # the least top-cap stress seen at a servo update [Pa]

    def steps_until_update(self, run: Run) -> int:
        taken = self.taken(run)
        every = self.config.check_every
        servo = run.config.servo.every
        return min(every - taken % every, servo - taken % servo)

    def update(self, run: Run) -> None:
        taken = self.taken(run)
        if taken % run.config.servo.every == 0:
            if self.config.stress > 0.0:
                self.servo.update(run, self.config.stress)
            else:
                self.servo.stress, self.servo.height, _ = cap_state(run)
            self.min_stress = min(self.min_stress, self.servo.stress)
        if taken % self.config.check_every == 0:
            self.ratio = run.sim.unbalanced_force_ratio()
            self.improved(run, "unbalanced_ratio", self.ratio)
            if not math.isfinite(getattr(self, "first_ratio", math.inf)):
                self.first_ratio = self.ratio

    def done(self, run: Run) -> bool:
        return self.ratio < self.config.ratio

    def finish(self, run: Run) -> None:
        run.specimen.set_top_velocity(run.sim, 0.0)

    def stop_condition(self) -> str:
        return f"stops when the unbalanced ratio is below {self.config.ratio:g}"

    def progress(self, run: Run) -> str:
        if getattr(self, "servo", None) is None:  # not set up
            return f"unbalanced ratio {self.ratio:.3g}"
        cap = f"top cap {self.servo.stress / 1e3:.2f} kPa"
        if self.config.stress > 0.0:
            cap += f" (servo target {self.config.stress / 1e3:g} kPa)"
        return f"unbalanced ratio {self.ratio:.3g}, {cap}"

    def fraction(self, run: Run) -> float | None:
        return log_fraction(getattr(self, "first_ratio", math.inf), self.ratio, self.config.ratio)


class ConsolidateStage(Stage):
    """Top-cap servo to the target stress; done when held within tolerance and steady."""

    PROGRESS = ("servo", "in_tolerance_since", "ratio")

    def setup(self, run: Run) -> None:
        super().setup(run)
        run.sim.control.gravity = tuple(float(g) for g in run.sim.model.gravity)
        run.sim.control.rings_free = True
        run.vertical_target = self.config.stress
        self.servo = Servo(run.config.servo)
        self.in_tolerance_since: int | None = None
        self.ratio = math.inf

    def steps_until_update(self, run: Run) -> int:
        every = run.config.servo.every
        return every - self.taken(run) % every

    def update(self, run: Run) -> None:
        self.servo.update(run, self.config.stress)
        step = run.sim.state.step
        error = abs(self.servo.stress - self.config.stress) / self.config.stress
        self.improved(run, "stress_error", error)
        if error <= self.config.tolerance:
            if self.in_tolerance_since is None:
                self.in_tolerance_since = step
                self.improved(run, "out_of_tolerance", 0.5)  # reaching the tolerance is progress, once
            held = step - self.in_tolerance_since
            if held >= self.config.hold_steps and held % 500 < run.config.servo.every:
                self.ratio = run.sim.unbalanced_force_ratio()
                self.improved(run, "unbalanced_ratio", self.ratio)
        else:
            self.in_tolerance_since = None

    def done(self, run: Run) -> bool:
        return self.in_tolerance_since is not None and self.ratio < self.config.ratio

    def finish(self, run: Run) -> None:
        run.height_reference = self.servo.height

    def stop_condition(self) -> str:
        c = self.config
        return (f"stops when the vertical stress is within {c.tolerance:.0%} of the target {c.stress / 1e3:g} kPa "
                f"for {c.hold_steps} steps and the unbalanced ratio is below {c.ratio:g}")

    def progress(self, run: Run) -> str:
        return (f"vertical stress {self.servo.stress / 1e3:.1f} kPa (target {self.config.stress / 1e3:g} kPa), "
                f"unbalanced ratio {self.ratio:.3g}")

    def fraction(self, run: Run) -> float | None:
        # Half for reaching the stress (its error shrinking from the first one seen), half for
        # the hold and the unbalanced ratio falling to its target.
        c = self.config
        error = abs(self.servo.stress - c.stress) / c.stress
        first = getattr(self, "first_error", None)
        if first is None or not math.isfinite(first):
            self.first_error = first = max(error, c.tolerance)
        reach = 1.0 if self.in_tolerance_since is not None else \
            min(1.0, max(0.0, (first - error) / max(first - c.tolerance, 1e-12)))
        if self.in_tolerance_since is None:
            return 0.5 * min(reach, 0.99)
        held = min(1.0, (run.sim.state.step - self.in_tolerance_since) / max(c.hold_steps, 1))
        steady = self._falling("first_ratio", self.ratio, c.ratio)
        return 0.5 + 0.25 * held + 0.25 * (steady or 0.0)


def shear_path(kind: str, amplitude: float):
    """Strain path gamma(phi) -> (along, across) the shear direction, and its derivative."""
    a = amplitude
    paths = {
        "cyclic": (lambda p: (a * math.sin(p), 0.0), lambda p: (a * math.cos(p), 0.0)),
        "circle": (lambda p: (a * math.sin(p), a * (1 - math.cos(p))), lambda p: (a * math.cos(p), a * math.sin(p))),
        "oval": (lambda p: (a * math.sin(p), 0.5 * a * (1 - math.cos(p))),
                 lambda p: (a * math.cos(p), 0.5 * a * math.sin(p))),
        "figure8": (lambda p: (a * math.sin(p), 0.5 * a * math.sin(2 * p)),
                    lambda p: (a * math.cos(p), a * math.cos(2 * p))),
    }
    return paths[kind]


class ShearStage(Stage):
    """Bottom cap along the shear path at the strain rate; top cap servoed (drained) or held; the rings
    free, or driven with their shares of the bottom cap's velocity (tdem.apparatus.rings)."""

    PROGRESS = ("target", "servo", "along", "across", "omega", "strain", "ring_shares")
    omega = 0.0
    ring_shares = np.zeros(0)  # (R,) driven rings' shares of the bottom cap's velocity; empty: free rings

    def setup(self, run: Run) -> None:
        super().setup(run)
        cfg = self.config
        run.sim.control.gravity = tuple(float(g) for g in run.sim.model.gravity)
        run.sim.control.rings_free = ring_motion.free_in_shear(run.config)
        self.target = cfg.stress or run.vertical_target
        self.servo = Servo(run.config.servo)
        self.servo.update(run, self.target)
        if cfg.mode == "constant_volume":
            run.specimen.set_top_velocity(run.sim, 0.0)
        if run.height_reference is None:
            run.height_reference = self.servo.height
        caps = run.specimen.cap_points(run.sim)
        run.shear_start = caps[0].copy()
        run.shear_start_top = caps[1].copy()
        run.shear_start_position = ball_positions(run.sim)
        if not run.sim.control.rings_free:
            self.ring_shares = ring_motion.drive_shares(run.specimen.rings.z_center, caps[0][2], caps[1][2])
        run.shear_direction = math.radians(cfg.direction_deg)
        run.shear_signed = cfg.path in ("monotonic", "cyclic")
        self.along = np.array([math.cos(run.shear_direction), math.sin(run.shear_direction), 0.0])
        self.across = np.array([-self.along[1], self.along[0], 0.0])
        if cfg.path != "monotonic":
            _, rate = shear_path(cfg.path, cfg.amplitude)
            phis = np.linspace(0.0, 2 * math.pi, 2001)
            speeds = [math.hypot(*rate(p)) for p in phis]
            length = float(np.trapezoid(speeds, phis))
            self.omega = 2 * math.pi * cfg.strain_rate / length  # mean path speed = strain rate
        self.strain = 0.0
        self._set_cap_velocity(run)

    def _phase(self, run: Run) -> float:
        return self.omega * self.taken(run) * run.sim.model.dt

    def _set_cap_velocity(self, run: Run) -> None:
        cfg = self.config
        if cfg.path == "monotonic":
            rate_along, rate_across = cfg.strain_rate, 0.0
        else:
            _, rate = shear_path(cfg.path, cfg.amplitude)
            d_along, d_across = rate(self._phase(run))
            rate_along, rate_across = d_along * self.omega, d_across * self.omega
        height = self.servo.height
        velocity = height * (rate_along * self.along + rate_across * self.across)
        run.specimen.set_bottom_velocity(run.sim, velocity)
        if len(self.ring_shares):
            run.sim.control.set_ring_drive(ring_motion.ring_drive(self.ring_shares, velocity))

    def steps_until_update(self, run: Run) -> int:
        every = run.config.servo.every
        return every - self.taken(run) % every

    def update(self, run: Run) -> None:
        if self.config.mode == "drained":
            self.servo.update(run, self.target)
        else:
            self.servo.stress, self.servo.height, _ = cap_state(run)
        bottom = run.specimen.bottom_point(run.sim)
        self.strain = float((bottom - run.shear_start) @ self.along / self.servo.height)
        self._set_cap_velocity(run)

    def done(self, run: Run) -> bool:
        if self.config.path == "monotonic":
            return self.strain >= self.config.target_strain
        return self._phase(run) >= 2 * math.pi * self.config.cycles

    def finish(self, run: Run) -> None:
        if len(self.ring_shares):  # a later stage that holds the rings holds them still
            run.sim.control.set_ring_drive(np.zeros((len(self.ring_shares), 3)))

    def stop_condition(self) -> str:
        if self.config.path == "monotonic":
            return f"stops at a shear strain of {100 * self.config.target_strain:g} %"
        return f"stops after {self.config.cycles:g} cycles of the {self.config.path} path"

    def fraction(self, run: Run) -> float | None:
        if self.config.path == "monotonic":
            return min(1.0, max(0.0, self.strain / self.config.target_strain))
        return min(1.0, self._phase(run) / (2 * math.pi * self.config.cycles))

    def progress(self, run: Run) -> str:
        target = f" (target {self.target / 1e3:g} kPa)" if self.config.mode == "drained" else ""
        return (f"shear strain {100 * self.strain:.2f} %, vertical stress {self.servo.stress / 1e3:.1f} kPa"
                + target)
