"""The generate stage: radius expansion at the target porosity, the friction loop, seating the grips.

Balls grow in ``increments`` steps from their lattice places to the sampled
radii at the preparation frictions, the overlaps relax, an optional friction
loop brings the packing to ``target_porosity``, and with glued caps the planes
held in front of the grips are released and the servo seats the grips in the
specimen. Table 1 is restored at the end.
"""

from __future__ import annotations

import math

from tdem.lifecycle.stages import (Run, Servo, Stage, hold_planes_before_grips, max_overlap_ratio, preparation_params,
                                   seats_grips, specimen_porosity)
from tdem.solver import laws
from tdem.solver.model import BALL_BALL

# Generate stage phases: expanding (increments, then relaxing overlaps), the friction loop, seating
# the caps' grips (only with grips held while expanding: glued caps), done.
EXPAND, LOOP, DONE, SEAT = 0, 1, 2, 3
# Seating ends when the top cap's stress is back within this fraction of the stage's servo stress.
# Not tighter: the proportional servo pressing the grips into a packing that still creeps under
# them holds below its target by the creep rate over its gain (seen: 12-15 % below, steadily,
# for 60,000 steps at an unbalanced ratio under 0.01, in tests/test_grips.py's glued specimen).
SEAT_TOLERANCE = 0.25
# While seating, a top cap still coming down by this fraction of the smallest ball radius within
# the stall window is progress: released onto its grips it must travel both grip layers' thickness
# (mm) through a packing that flows between the grips, at the servo's pace under a small load.
SEAT_DESCENT = 0.1


class GenerateStage(Stage):
    """Radius expansion in `increments` steps to the sampled radii at the preparation frictions, then
    relax overlaps; optionally the friction loop to `target_porosity`; Table 1 restored at the end."""

    PROGRESS = ("factor", "working_params", "prep_params", "servo", "done_increments", "last_increment", "overlap",
                "phase", "friction_step", "loop_start", "porosity", "ratio", "seat_lowest")

    def setup(self, run: Run) -> None:
        super().setup(run)
        run.sim.control.gravity = (0.0, 0.0, 0.0)
        run.sim.control.rings_free = False
        self.factor = (1.0 / run.specimen.initial_scale) ** (1.0 / self.config.increments)
        # Expansion at the preparation frictions (PFC4 practice: 0; Thornton: a
        # higher friction jams the packing looser); Table 1 returns at the end.
        self.working_params = run.sim.control.family_params
        self.prep_params = preparation_params(self.working_params, self.config)
        run.sim.set_friction(self.prep_params)
        # The top cap holds a small stress instead of a fixed mould height, so
        # the locked-in overlaps of a jammed expansion can relax.
        self.servo = Servo(run.config.servo)
        self.seats = seats_grips(run.sim)
        hold_planes_before_grips(run.sim, hold=True)
        self.done_increments = 0
        self.last_increment = run.sim.state.step
        self.overlap = math.inf
        self.phase = EXPAND
        self.friction_step = 0
        self.loop_start = 0
        self.porosity = math.nan
        self.ratio = math.inf
        self.seat_lowest = math.inf  # the top cap's lowest height while seating [m]
        self.failure: str | None = None

    def load_progress(self, run: Run, progress: dict) -> None:
        super().load_progress(run, progress)
        self.seats = seats_grips(run.sim)
        self.phase, self.friction_step, self.loop_start = int(self.phase), int(self.friction_step), \
            int(self.loop_start)
        self.failure = None

    def steps_until_update(self, run: Run) -> int:
        every = run.config.servo.every
        to_servo = every - self.taken(run) % every
        if self.phase in (LOOP, SEAT):
            check = self.config.check_every
            return max(1, min(to_servo, check - (run.sim.state.step - self.loop_start) % check))
        to_increment = self.config.cycles - (run.sim.state.step - self.last_increment)
        return max(1, min(to_increment, to_servo))

    def update(self, run: Run) -> None:
        self.servo.update(run, self.config.stress)
        if self.phase == LOOP:
            self._loop(run)
            return
        if self.phase == SEAT:
            self._seat(run)
            return
        if run.sim.state.step - self.last_increment < self.config.cycles:
            return
        if self.done_increments < self.config.increments:
            run.sim.scale_ball_radii(self.factor)
            self.done_increments += 1
            self.last_increment = run.sim.state.step
            self.improved(run, "increments_left", self.config.increments - self.done_increments + 0.5)
            return
        self.overlap = max_overlap_ratio(run.sim)
        self.last_increment = run.sim.state.step - self.config.cycles // 2
        self.improved(run, "overlap", self.overlap)
        if self.overlap < self.config.overlap_tolerance:
            if self.config.target_porosity:
                self.phase = LOOP
                self.loop_start = run.sim.state.step
            else:
                self._packed(run)

    def _packed(self, run: Run) -> None:
        """The packing is made: done, or (grips held while expanding) release the planes onto the grips
        and seat them."""
        if not self.seats:
            self.phase = DONE
            return
        hold_planes_before_grips(run.sim, hold=False)
        # The servo's error integral belongs to the held planes: carried over, the expansion's
        # excess stress (hundreds of kPa on the paper case) would hold the released cap up, away
        # from the grips it must seat, for as long as it took to sum.
        self.servo.integral = 0.0
        self.phase = SEAT
        self.loop_start = run.sim.state.step
        self.ratio = math.inf

    def _seat(self, run: Run) -> None:
        """With the planes back at the faces, the servo presses the top cap's grips into the specimen
        until its stress is back at the stage's servo stress and the specimen is in equilibrium."""
        cfg = self.config
        if (run.sim.state.step - self.loop_start) % cfg.check_every:
            return
        self.ratio = run.sim.unbalanced_force_ratio()
        # Two stop measures, progress in either is progress: released onto its grips the top cap
        # first loses load and the servo takes it back while the packing calms, and the
        # unbalanced ratio taken just after the release is lower than it is a little later.
        gap = abs(self.servo.stress - cfg.stress) / cfg.stress
        self.improved(run, "seat_unbalanced_ratio", self.ratio)
        self.improved(run, "seat_stress_gap", gap)
        if self.servo.height < self.seat_lowest - SEAT_DESCENT * float(run.specimen.target_radius.min()):
            self.seat_lowest = self.servo.height
            self.last_improvement = run.sim.state.step
        if self.ratio < cfg.equilibrium_ratio and gap <= SEAT_TOLERANCE:
            self.phase = DONE

    def _loop(self, run: Run) -> None:
        """At one preparation friction: cycle until the unbalanced ratio is below equilibrium_ratio;
        then measure the porosity and either stop or lower every preparation friction by the factor."""
        cfg = self.config
        if (run.sim.state.step - self.loop_start) % cfg.check_every:
            return
        self.ratio = run.sim.unbalanced_force_ratio()
        self.improved(run, "unbalanced_ratio", self.ratio)
        if self.ratio >= cfg.equilibrium_ratio:
            return
        self.porosity = specimen_porosity(run, cfg.porosity_region)
        target, tolerance = cfg.target_porosity, cfg.porosity_tolerance
        if abs(self.porosity - target) <= tolerance and max_overlap_ratio(run.sim) < cfg.overlap_tolerance:
            self._packed(run)
        elif self.porosity < target - tolerance:
            advice = ("raise fric_prep (the preparation friction): it packs denser than the target"
                      if self.friction_step == 0 else
                      "take a friction_step_factor closer to 1: the last step overshot the target")
            self.failure = self._unreached(f"went below it; {advice}")
        elif self.porosity > target + tolerance and self.friction_step >= cfg.friction_steps:
            self.failure = self._unreached(f"still above it after {self.friction_step} friction steps "
                                           f"(friction_steps); lower fric_prep or the target, or allow more steps")
        elif self.porosity > target + tolerance:
            self.friction_step += 1
            self.prep_params[:, laws.FRIC] *= cfg.friction_step_factor
            self.prep_params[:, laws.RR_FRIC] *= cfg.friction_step_factor
            run.sim.set_friction(self.prep_params)
            self.loop_start = run.sim.state.step
            self.ratio = math.inf
            self.best.pop("unbalanced_ratio", None)  # a new friction: a new equilibrium to reach
            self.improved(run, "friction_steps_left", cfg.friction_steps - self.friction_step + 0.5)

    def _unreached(self, how: str) -> str:
        cfg = self.config
        return (f"target porosity {cfg.target_porosity:g} (+- {cfg.porosity_tolerance:g}) in the "
                f"{cfg.porosity_region} not reached: porosity {self.porosity:.4f} {how}; ball-ball preparation "
                f"friction now {self.prep_params[BALL_BALL, laws.FRIC]:.3g}")

    def stalled(self, run: Run) -> str | None:
        return self.failure or super().stalled(run)

    def done(self, run: Run) -> bool:
        return self.phase == DONE

    def finish(self, run: Run) -> None:
        run.sim.set_friction(self.working_params)
        run.specimen.set_top_velocity(run.sim, 0.0)

    def stop_condition(self) -> str:
        cfg = self.config
        text = (f"stops after {cfg.increments} increments with max overlap / radius below "
                f"{cfg.overlap_tolerance:g}")
        if cfg.target_porosity:
            text += (f", then at a porosity within {cfg.porosity_tolerance:g} of {cfg.target_porosity:g} in the "
                     f"{cfg.porosity_region} (friction steps of x{cfg.friction_step_factor:g}, at most "
                     f"{cfg.friction_steps})")
        if getattr(self, "seats", False):
            text += (f"; then (glued caps) until the top cap is back within {SEAT_TOLERANCE:.0%} of "
                     f"{cfg.stress / 1e3:g} kPa on its grips at an unbalanced ratio below {cfg.equilibrium_ratio:g}")
        return text

    def progress(self, run: Run) -> str:
        text = (f"expansion {self.done_increments}/{self.config.increments}, max overlap {self.overlap:.3g}, "
                f"top cap {self.servo.stress / 1e3:.1f} kPa (servo target {self.config.stress / 1e3:.1f} kPa)")
        if self.phase == SEAT:
            text += (f", seating the caps' grips (unbalanced ratio {self.ratio:.3g}, height "
                     f"{self.servo.height * 1e3:.2f} mm)")
        elif self.phase != EXPAND and self.config.target_porosity:
            text += (f", friction step {self.friction_step} (ball-ball {self.prep_params[BALL_BALL, laws.FRIC]:.3g}), "
                     f"unbalanced ratio {self.ratio:.3g}, porosity {self.porosity:.4f} "
                     f"(target {self.config.target_porosity:g})")
        return text

    def fraction(self, run: Run) -> float | None:
        # The expansion increments (a fixed number of cycles each), then one more share for the
        # relaxation: the max overlap falling to its tolerance, on a log scale; with grips to seat,
        # one more for the seating: the unbalanced ratio falling to equilibrium_ratio (on the paper
        # case seating takes two thirds of the stage's steps).
        if self.phase == DONE:
            return 1.0
        increments = self.config.increments
        share = 1.0 / (increments + 1 + (1 if self.seats else 0))
        if self.done_increments < increments:
            partial = min(1.0, (run.sim.state.step - self.last_increment) / self.config.cycles)
            return (self.done_increments + partial) * share
        if self.phase == SEAT:
            seated = self._falling("first_seat_ratio", self.ratio, self.config.equilibrium_ratio)
            return (increments + 1 + (seated or 0.0)) * share
        relaxed = self._falling("first_overlap", self.overlap, self.config.overlap_tolerance)
        return (increments + (relaxed or 0.0)) * share
