"""Run configuration: TOML loaded into frozen, validated dataclasses.

No Taichi here, so a bad config is reported before any kernel compiles.
Every problem is collected and reported at once, each naming its key path
(``contact.ball_ball.fric: must be >= 0, got -0.1``).

Each field's ``metadata`` holds its checks: ``min``/``max`` (inclusive),
``gt``/``lt`` (exclusive), ``choices``, ``length`` for vectors, and ``doc``.
This module holds the schema and the checks of the whole config; the generic
building of tables and the TOML writer are tdem.config.tables, the grading
tdem.config.grading, the specimen's size checks tdem.config.sizes, the generated reference
tdem.config.reference.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# toml_value is re-exported: the CLI and the API write --set values with it.
from tdem.config.sizes import check_cell, check_grading
from tdem.config.tables import apply_override, as_raw, build, parse_override, to_toml, toml_value  # noqa: F401
from tdem.errors import ConfigError

Vec3 = tuple[float, float, float]


def _f(default: Any = dataclasses.MISSING, **checks: Any) -> Any:
    """A dataclass field with validation metadata."""
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=checks)


# ----------------------------------------------------------------------------
# Sections


# Lists of choices, each written once (the config's checks, the CLI's flags, tdem.solver.runtime and
# tdem.viz take them from here).
ARCHES = ("cpu", "cuda", "gpu", "vulkan", "metal")  # Taichi backends
PRECISIONS = ("f64", "mixed")  # simulation.precision: the solver's real type (tdem.solver.runtime)
RERUN_MODES = ("none", "save", "serve", "connect")  # viz.rerun
FRAME_VIEWS = ("cutaway", "forces", "slice")  # PNG views, live (viz.frame_views) and tdem render
LIVE_COLORS = ("displacement", "velocity", "stage")  # viz.color_by
RENDER_COLORS = ("displacement", "velocity", "radius")  # tdem render --color-by (snapshots have radii, no stage)
FORCE_SELECTIONS = ("all", "above_mean", "none")  # viz.forces: contacts rerun logs
FRAME_FORCE_SELECTIONS = ("all", "above_mean")  # contacts a force frame draws
WAIT_POLICIES = ("spin", "passive", "active")  # simulation.wait_policy (tdem.solver.step, tdem.solver.awake)
SPECIMEN_KINDS = ("cylinder", "periodic")  # specimen.kind: the apparatus, or a periodic cell (tdem.apparatus.cell)
RING_GEOMETRIES = ("pebble", "smooth")  # ring.kind: clumps of pebbles or exact cylinder bands
RING_MOTIONS = ("free", "driven")  # ring.motion: what moves the rings in shear (tdem.apparatus.rings)
RERUN_SERVE_PORT = 9877  # rerun = serve: not 9876, the viewer's own (`rerun URL` would hand the stream to itself)


@dataclass(frozen=True, kw_only=True)
class SimulationConfig:
    """Time stepping and where it runs."""

    dt: float = _f(1.0e-6, gt=0.0, doc="time step [s]")
    gravity: Vec3 = _f((0.0, 0.0, -9.81), doc="gravitational acceleration [m/s^2]")
    arch: str = _f("cpu", choices=ARCHES)
    precision: str = _f("f64", choices=PRECISIONS,
                        doc="\"f64\": every quantity in float64; \"mixed\": positions (and the geometry they "
                            "meet) in float64, contact forces, springs, velocities, spins and the law's "
                            "arithmetic in float32, for GPUs with slow float64 (explanation/performance)")
    seed: int = _f(0, min=0, max=2**63 - 1, doc="seed for every random choice of the run")
    wait_policy: str = _f("spin", choices=WAIT_POLICIES,
                          doc="arch cpu: how Taichi's workers wait for each other. \"spin\" (x86-64 Linux; "
                              "elsewhere \"passive\"): the step's loops run by a team of workers, a run of steps "
                              "a launch, and a worker waiting for the others spins, then yields its core; "
                              "\"passive\": one launch a loop, idle workers sleep between the loops; "
                              "\"active\": \"passive\" with a lowest-priority spinner on each core. Results "
                              "are the same bit for bit (explanation/performance)")


@dataclass(frozen=True, kw_only=True)
class DampingConfig:
    """PFC local (non-viscous) damping, per degree of freedom."""

    local: float = _f(0.7, min=0.0, lt=1.0, doc="local damping coefficient alpha [-]")


# Contact laws by name: tdem.solver.laws.LAWS holds one entry for each (a test checks they agree).
CONTACT_MODELS = ("rrlinear",)


@dataclass(frozen=True, kw_only=True)
class ContactFamilyConfig:
    """Parameters of one PFC rrlinear contact family (deformability method)."""

    model: str = _f("rrlinear", choices=CONTACT_MODELS, doc="contact law (tdem.solver.laws.LAWS)")
    emod: float = _f(gt=0.0, doc="effective modulus E* [Pa]")
    kratio: float = _f(1.0, gt=0.0, doc="normal-to-shear stiffness ratio kn/ks [-]")
    fric: float = _f(0.5, min=0.0, doc="friction coefficient [-]")
    rr_fric: float = _f(0.0, min=0.0, doc="rolling resistance coefficient [-]")
    dp_nratio: float = _f(0.2, min=0.0, lt=1.0, doc="normal critical damping ratio [-]")
    dp_sratio: float = _f(0.2, min=0.0, lt=1.0, doc="shear critical damping ratio [-]")
    dp_mode: int = _f(0, choices=(0, 1, 2, 3), doc="PFC dp_mode")


def _family(emod: float, fric: float, rr_fric: float) -> Any:
    return field(default_factory=lambda: ContactFamilyConfig(emod=emod, fric=fric, rr_fric=rr_fric))


@dataclass(frozen=True, kw_only=True)
class ContactConfig:
    """The three contact families of the paper's Table 1 (defaults)."""

    ball_ball: ContactFamilyConfig = _family(1.5e7, 0.6, 0.2)
    ball_facet: ContactFamilyConfig = _family(4.0e7, 0.9, 0.2)
    ball_pebble: ContactFamilyConfig = _family(4.0e7, 0.1, 0.1)


@dataclass(frozen=True, kw_only=True)
class NeighborConfig:
    """Verlet list settings."""

    skin: float = _f(0.0, min=0.0, doc="Verlet skin [m]; 0 picks 0.2 x the smallest ball radius")
    slots: int = _f(0, min=0, doc="initial neighbour-list capacity per ball (the list holds this times the ball count "
                                      "slots and grows on overflow); 0 = 6")
    reorder: bool = _f(True, doc="at a rebuild, move the balls into cell order in memory when their order has decayed "
                                 "(balls given in any order step up to 2x slower; results are kept by ball id); "
                                 "false keeps them in the order given")


@dataclass(frozen=True, kw_only=True)
class BallConfig:
    """One explicitly listed ball."""

    position: Vec3 = _f(doc="centre [m]")
    radius: float = _f(gt=0.0, doc="radius [m]")
    velocity: Vec3 = _f((0.0, 0.0, 0.0), doc="[m/s]")
    angular_velocity: Vec3 = _f((0.0, 0.0, 0.0), doc="[rad/s]")
    density: float = _f(2650.0, gt=0.0, doc="[kg/m^3]")


@dataclass(frozen=True, kw_only=True)
class FacetConfig:
    """An infinite plane; balls live on the side its normal points to."""

    name: str = _f(doc="unique name, e.g. floor or cap_top")
    point: Vec3 = _f(doc="a point on the plane [m]")
    normal: Vec3 = _f(doc="normal pointing into the domain (normalised on load)")
    velocity: Vec3 = _f((0.0, 0.0, 0.0), doc="translation velocity [m/s]")


@dataclass(frozen=True, kw_only=True)
class CycleStageConfig:
    """Plain time stepping for a fixed number of steps."""

    kind: str = _f("cycle", choices=("cycle",))
    name: str = _f("", doc="stage label; defaults to kind")
    steps: int = _f(gt=0, doc="number of steps")
    record_every: int = _f(100, gt=0, doc="steps between records")


@dataclass(frozen=True, kw_only=True)
class GenerateStageConfig:
    """Radius expansion to the specimen's target porosity in the mould (gravity off, rings held, top cap servoed)."""

    kind: str = _f("generate", choices=("generate",))
    name: str = _f("")
    increments: int = _f(5, gt=0, doc="radius expansion increments")
    cycles: int = _f(400, gt=0, doc="steps after each increment")
    overlap_tolerance: float = _f(0.02, gt=0.0, doc="stop when max overlap / radius is below this [-]")
    # Preparation friction (Thornton's method: the higher, the looser the packing);
    # the Table 1 values of [contact] return at the end of the stage.
    fric_prep: float = _f(0.0, min=0.0, doc="ball-ball friction coefficient while expanding [-] (PFC: 0)")
    rr_fric_prep: float = _f(0.0, min=0.0, doc="ball-ball rolling resistance coefficient while expanding [-]")
    cap_fric_prep: float = _f(0.0, min=0.0, doc="ball-facet (cap) friction coefficient while expanding [-]")
    ring_fric_prep: float = _f(0.0, min=0.0, doc="ball-pebble (ring) friction coefficient while expanding [-]")
    # Closed loop (Yade's friction decrease): after the expansion, multiply every
    # preparation friction by friction_step_factor and cycle to equilibrium,
    # until the porosity in porosity_region is within porosity_tolerance of the target.
    target_porosity: float = _f(0.0, min=0.0, lt=1.0, doc="porosity to reach after expansion [-]; 0 = no loop")
    porosity_region: str = _f("mould", choices=("mould", "spheres"),
                              doc="where target_porosity is measured: between the caps in the whole mould, or "
                                  "the mean of the five measurement spheres")
    porosity_tolerance: float = _f(0.005, gt=0.0, lt=1.0, doc="accepted |porosity - target_porosity| [-]")
    friction_step_factor: float = _f(0.5, gt=0.0, lt=1.0, doc="preparation frictions multiply by this per step [-]")
    friction_steps: int = _f(12, min=0, doc="most friction decreases before the loop fails")
    equilibrium_ratio: float = _f(0.01, gt=0.0, doc="unbalanced-force ratio that ends the cycling at one "
                                                    "friction [-]")
    check_every: int = _f(200, gt=0, doc="steps between equilibrium checks of the loop")
    stress: float = _f(5.0e3, gt=0.0, doc="top-cap servo stress while expanding [Pa]")
    stall_steps: int = _f(20000, min=0, doc="fail early when the stop measure has not improved by 5 % "
                                           "on its best within this many steps; 0 = never")
    max_steps: int = _f(200000, gt=0, doc="step budget")
    record_every: int = _f(1000, gt=0)

    # Keys that were replaced: a config still giving one gets this message (a migration, not "unknown key").
    REMOVED_KEYS = {"friction_factor": "replaced by fric_prep, rr_fric_prep, cap_fric_prep and ring_fric_prep "
                                       "(friction coefficients while expanding, not a factor on Table 1): "
                                       "friction_factor = f is fric_prep = f x contact.ball_ball.fric, "
                                       "rr_fric_prep = f x contact.ball_ball.rr_fric, cap_fric_prep = f x "
                                       "contact.ball_facet.fric, ring_fric_prep = f x contact.ball_pebble.fric"}


@dataclass(frozen=True, kw_only=True)
class SettleStageConfig:
    """Gravity on, until the mean unbalanced-force ratio falls below `ratio`; the top cap keeps a small
    servo stress, so that no loose layer forms under it."""

    kind: str = _f("settle", choices=("settle",))
    name: str = _f("")
    stress: float = _f(5.0e3, min=0.0, doc="top-cap servo stress while settling [Pa] (the generate stage's "
                                           "servo); 0 holds the cap where generation left it")
    ratio: float = _f(1.0e-2, gt=0.0, doc="mean unbalanced force / mean contact force [-]")
    check_every: int = _f(200, gt=0)
    stall_steps: int = _f(20000, min=0, doc="fail early when the stop measure has not improved by 5 % "
                                           "on its best within this many steps; 0 = never")
    max_steps: int = _f(200000, gt=0)
    record_every: int = _f(1000, gt=0)


@dataclass(frozen=True, kw_only=True)
class ConsolidateStageConfig:
    """Top-cap servo to `stress`, held until stress and unbalanced force are steady."""

    kind: str = _f("consolidate", choices=("consolidate",))
    name: str = _f("")
    stress: float = _f(200.0e3, gt=0.0, doc="target vertical stress [Pa]")
    tolerance: float = _f(0.02, gt=0.0, lt=1.0, doc="relative stress tolerance [-]")
    ratio: float = _f(1.0e-2, gt=0.0, doc="unbalanced-force ratio to call it steady [-]")
    hold_steps: int = _f(2000, min=0, doc="steps the stress must stay in tolerance")
    stall_steps: int = _f(20000, min=0, doc="fail early when the stop measure has not improved by 5 % "
                                           "on its best within this many steps; 0 = never")
    max_steps: int = _f(300000, gt=0)
    record_every: int = _f(1000, gt=0)


@dataclass(frozen=True, kw_only=True)
class ShearStageConfig:
    """The bottom cap moves along a shear path; the top cap is servoed (drained) or held."""

    kind: str = _f("shear", choices=("shear",))
    name: str = _f("")
    mode: str = _f("drained", choices=("drained", "constant_volume"))
    path: str = _f("monotonic", choices=("monotonic", "cyclic", "circle", "oval", "figure8"))
    direction_deg: float = _f(0.0, doc="shear direction from +x in the x-y plane [deg]")
    strain_rate: float = _f(1.0, gt=0.0, doc="shear strain rate along the path [1/s]")
    target_strain: float = _f(0.40, gt=0.0, doc="monotonic: stop at this shear strain [-]")
    amplitude: float = _f(0.05, gt=0.0, doc="cyclic/bidirectional paths: strain amplitude [-]")
    cycles: float = _f(1.0, gt=0.0, doc="cyclic/bidirectional paths: number of cycles")
    stress: float = _f(0.0, min=0.0, doc="drained vertical stress [Pa]; 0 keeps the consolidation target")
    max_steps: int = _f(2000000, gt=0)
    record_every: int = _f(2000, gt=0)


@dataclass(frozen=True, kw_only=True)
class GradingConfig:
    """Sieve curve (mass percent passing) and a grain-size scale factor."""

    sieve_size: tuple[float, ...] = _f((0.60e-3, 0.71e-3, 0.85e-3, 1.00e-3, 1.18e-3), doc="diameters [m]")
    percent_passing: tuple[float, ...] = _f((0.0, 12.0, 45.0, 80.0, 100.0), doc="[%]")
    scale: float = _f(2.335, gt=0.0, doc="multiplies every diameter (2.335: ~14,061 balls in the paper's mould)")


@dataclass(frozen=True, kw_only=True)
class SpecimenConfig:
    """The specimen: the apparatus's cylinder (mould, grading and generation porosity: paper defaults) or
    a periodic cell of the same grading."""

    kind: str = _f("cylinder", choices=SPECIMEN_KINDS,
                   doc="cylinder: the VDDCSS apparatus, caps and ring stack; periodic: a periodic cell of the same "
                       "grading, porosity and height with no caps or rings, consolidated and sheared by its "
                       "velocity gradient (Lees-Edwards images; no gravity)")
    cell_width: float = _f(0.0, min=0.0, doc="the periodic cell's side in x and y [m]; 0 = the side of a square of "
                                             "the cylinder's cross-section (the same volume and ball count)")
    diameter: float = _f(0.070, gt=0.0, doc="[m]")
    mould_height: float = _f(0.022, gt=0.0, doc="generation height [m]")
    ring_cover: float = _f(1.1, min=1.0, doc="ring stack height / mould height (room to relax) [-]")
    porosity: float = _f(0.37, gt=0.0, lt=1.0, doc="generation target porosity [-]")
    particle_count: int = _f(0, min=0, doc="0 derives it from porosity, mould volume and grading")
    density: float = _f(2650.0, gt=0.0, doc="[kg/m^3]")
    grading: GradingConfig = field(default_factory=GradingConfig)


@dataclass(frozen=True, kw_only=True)
class RingConfig:
    """The lateral ring stack: rigid rings free in x-y, fixed in z, no ring-ring contact."""

    kind: str = _f("pebble", choices=RING_GEOMETRIES, doc="clump of pebbles (paper) or exact cylinder band")
    motion: str = _f("free", choices=RING_MOTIONS,
                     doc="free: pushed by the sand alone (paper); driven: kinematic in shear, each ring's x-y "
                         "velocity linear in its height from the bottom cap's to the top cap's (zero), along the "
                         "shear path (the conventional models: Asadzadeh and Soroush; Bernhardt et al.). Before "
                         "shear both kinds are held and released alike")
    height: float = _f(1.16e-3, gt=0.0, doc="[m]")
    thickness: float = _f(2.0e-3, gt=0.0, doc="radial thickness, for the ring mass [m]")
    density: float = _f(7850.0, gt=0.0, doc="steel [kg/m^3]")
    pebble_radius: float = _f(0.0, min=0.0, doc="0 = half the ring height")
    pebble_spacing: float = _f(0.0, min=0.0, doc="centre distance along the ring; 0 = one pebble radius")


@dataclass(frozen=True, kw_only=True)
class CapConfig:
    """The faces of both caps (the apparatus' caps have ring-shaped upheavals that grip the sand).

    flat: planes only (the paper's model: the grip is in the ball_facet friction);
    glued: a layer of balls sampled from the grading, fixed to each cap face at a stated
    coverage, moving with the cap; ridges: concentric rows of pebbles on each face. Balls
    meet glued balls and ridge pebbles with the ball_facet family of Table 1, as they meet
    the plane between them.
    """

    kind: str = _f("flat", choices=("flat", "glued", "ridges"), doc="cap faces: planes, planes with glued balls, "
                                                                   "or planes with ridges (docs: the apparatus, the caps)")
    coverage: float = _f(0.3, gt=0.0, max=0.5, doc="glued: share of each cap face the glued balls cover "
                                                   "(projected discs; random placement jams near 0.55) [-]")
    ridge_height: float = _f(1.0e-3, gt=0.0, doc="ridges: height of a ridge above the face [m] (pebble radius "
                                                 "= half of it)")
    ridge_spacing: float = _f(5.0e-3, gt=0.0, doc="ridges: radial distance between neighbouring ridges, the "
                                                  "first at this radius [m]")


@dataclass(frozen=True, kw_only=True)
class ServoConfig:
    """Top-cap servo (PFC wall servo: v = G (sigma_target - sigma), G = gain A / (K dt)), with an optional
    integral action that removes the steady lag of a cap following a specimen that contracts or dilates."""

    gain: float = _f(0.5, gt=0.0, max=1.0, doc="relaxation factor alpha [-]")
    max_velocity: float = _f(0.05, gt=0.0, doc="[m/s]")
    every: int = _f(10, gt=0, doc="steps between servo updates")
    integral_time: float = _f(0.0, min=0.0, doc="integral action's time T_i: v = G (e + (1 / T_i) * integral of "
                                                "e dt), e = sigma_target - sigma, summed over each stage; 0 = "
                                                "proportional only [s]")


@dataclass(frozen=True, kw_only=True)
class VizConfig:
    """Live and headless visualisation; each `tdem run` viz flag is a shorthand for `--set viz.<key>=...`."""

    rerun: str = _f("none", choices=RERUN_MODES,
                    doc="save: DIR/tdem.rrd; serve: gRPC on 127.0.0.1 (+ file); connect: to rerun_url (+ file)")
    rerun_url: str = _f("", doc="viewer URL for rerun = connect, e.g. rerun+http://127.0.0.1:9876/proxy")
    rerun_port: int = _f(RERUN_SERVE_PORT, min=1, max=65535,
                         doc="port for rerun = serve (not 9876, the viewer's own default)")
    serve_linger: float = _f(600.0, min=0.0, doc="rerun = serve: seconds the server stays up after the run "
                                                 "(Ctrl-C ends it sooner); 0 = stop with the run [s]")
    log_every: int = _f(1000, gt=0, doc="steps between rerun logs of the 3-D scene and roses (the series are "
                                        "logged at every record)")
    forces: str = _f("all", choices=FORCE_SELECTIONS, doc="contact forces rerun logs")
    frame_every: int = _f(0, min=0, doc="steps between PNG frames in DIR/frames; 0 = none")
    frame_views: tuple[str, ...] = _f(FRAME_VIEWS, choices=FRAME_VIEWS,
                                      doc="views rendered as PNG frames")
    frame_forces: str = _f("above_mean", choices=FRAME_FORCE_SELECTIONS,
                           doc="contacts the force-network frame draws (above_mean: the strong chains)")
    resolution: tuple[int, int] = _f((1280, 720), doc="PNG frame width, height [px]")
    color_by: str = _f("displacement", choices=LIVE_COLORS,
                       doc="particle colour in rerun and frames (frames use displacement for stage)")
    color_range: tuple[float, float] = _f((0.0, 0.0), doc="colour-bar range of frames, fixed for the run; [0, 0] "
                                                          "= from the config (bottom-cap travel or speed in "
                                                          "shear) [m or m/s]")
    force_range: tuple[float, float] = _f((0.0, 0.0), doc="normal-force range of the force frames' colours and "
                                                          "widths and of rerun's force network, fixed for the run; "
                                                          "[0, 0] = 0 to 4 sigma d^2 (sigma the largest stage "
                                                          "stress, d the mean ball diameter; about the strongest "
                                                          "1 % of contacts in shear) [N]")


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    """What is written to DIR/results.h5."""

    trajectory: bool = _f(True, doc="record positions/velocities/spins of listed balls at each record")
    snapshot_every: int = _f(0, min=0, doc="steps between /snapshots groups; 0 = only at stage ends")
    checkpoint_every: int = _f(20000, min=0, doc="steps between checkpoints in DIR/checkpoints (the last two "
                                                 "are kept; also at each stage end and on interruption); 0 = "
                                                 "only those")
    snapshot_at_strain: tuple[float, ...] = _f((), gt=0.0, doc="shear strains [-] at which the shear stage also "
                                                 "writes a /snapshots group (first record at or past each), "
                                                 "for tdem report's roses and profiles, e.g. [0.05, 0.15, 0.2, 0.4]")


StageConfig = CycleStageConfig | GenerateStageConfig | SettleStageConfig | ConsolidateStageConfig | ShearStageConfig
# The stage kinds, each named once: by its config's `kind` field.
STAGE_KINDS: dict[str, type] = {tp.__dataclass_fields__["kind"].default: tp for tp in StageConfig.__args__}


@dataclass(frozen=True, kw_only=True)
class Config:
    """A whole run."""

    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    damping: DampingConfig = field(default_factory=DampingConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    neighbors: NeighborConfig = field(default_factory=NeighborConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    viz: VizConfig = field(default_factory=VizConfig)
    specimen: SpecimenConfig | None = None
    ring: RingConfig = field(default_factory=RingConfig)
    caps: CapConfig = field(default_factory=CapConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    balls: tuple[BallConfig, ...] = ()
    facets: tuple[FacetConfig, ...] = ()
    stages: tuple[StageConfig, ...] = ()
    source_text: str = field(default="", metadata={"internal": True})

    def set(self, *overrides: str) -> "Config":
        """A new config with ``--set``-style overrides (``"contact.ball_ball.fric=0.5"``), checked as a
        loaded one is (ConfigError naming each bad key)."""
        return load_text(effective_toml(self), tuple(overrides))

    def to_toml(self) -> str:
        """The config with every key resolved, as TOML that loads back to it (``tdem config`` prints it)."""
        return effective_toml(self)


# ----------------------------------------------------------------------------
# Validation of the whole (the generic building of each table: tdem.config.tables)



def _check_whole(config: Config, problems: list[str]) -> None:
    """Checks that span several keys."""
    names = [f.name for f in config.facets]
    for i, name in enumerate(names):
        if names.index(name) != i:
            problems.append(f"facets[{i}].name: duplicate facet name {name!r}")
    for i, facet in enumerate(config.facets):
        if sum(c * c for c in facet.normal) == 0.0:
            problems.append(f"facets[{i}].normal: must be non-zero")
    if not config.stages:
        problems.append("stages: at least one [[stages]] entry is required")
    if config.viz.rerun == "connect" and not config.viz.rerun_url:
        problems.append("viz.rerun_url: required when viz.rerun = 'connect'")
    for key in ("color_range", "force_range"):
        lo, hi = getattr(config.viz, key)
        if (lo, hi) != (0.0, 0.0) and not (0.0 <= lo < hi):
            problems.append(f"viz.{key}: must be [0, 0] (automatic) or [lo, hi] with 0 <= lo < hi, "
                            f"got {[lo, hi]}")
    if min(config.viz.resolution) < 16:
        problems.append(f"viz.resolution: must be at least 16 x 16 px, got {list(config.viz.resolution)}")
    specimen_kinds = {"generate", "settle", "consolidate", "shear"}
    if config.specimen is None:
        for i, stage in enumerate(config.stages):
            if stage.kind in specimen_kinds:
                problems.append(f"stages[{i}].kind: {stage.kind!r} needs a [specimen] section")
        if not config.balls:
            problems.append("balls: a config needs [[balls]] or a [specimen] section")
    else:
        if config.balls:
            problems.append("balls: give either [[balls]] or a [specimen], not both")
        kinds = [s.kind for s in config.stages]
        if kinds and kinds[0] != "generate":
            problems.append("stages[0].kind: a specimen run starts with a 'generate' stage")
        for name in ("cap_top", "cap_bottom"):
            if name in [f.name for f in config.facets]:
                problems.append(f"facets: {name!r} is made by the specimen; do not list it")
        grading = config.specimen.grading
        if len(grading.sieve_size) != len(grading.percent_passing):
            problems.append("specimen.grading.percent_passing: needs one value per sieve_size")
        else:
            check_grading(config.specimen, problems)
        if config.specimen.kind == "periodic":
            check_cell(config, problems)
        ring = config.ring
        if ring.pebble_radius and ring.pebble_radius < 0.5 * ring.height:
            problems.append("ring.pebble_radius: must be >= half the ring height, or rows leave gaps")
        pebble_radius = ring.pebble_radius or 0.5 * ring.height
        caps, spec = config.caps, config.specimen
        if caps.kind == "ridges":
            if 2.0 * caps.ridge_height > 0.5 * spec.mould_height:
                problems.append(f"caps.ridge_height: {caps.ridge_height:g} m on both caps takes more than half "
                                f"the {spec.mould_height:g} m mould")
            if caps.ridge_spacing + caps.ridge_height > 0.5 * spec.diameter:
                problems.append(f"caps.ridge_spacing: {caps.ridge_spacing:g} m leaves no ridge inside the "
                                f"{spec.diameter:g} m specimen")
            elif caps.ridge_spacing < caps.ridge_height:
                problems.append(f"caps.ridge_spacing: must be at least the ridge height ({caps.ridge_height:g} m) "
                                f"so that ridges do not merge, got {caps.ridge_spacing:g}")
        if caps.kind == "glued" and spec.grading.sieve_size and \
                3.0 * spec.grading.scale * max(spec.grading.sieve_size) > spec.mould_height:
            problems.append("caps.kind: glued balls as large as the grading's on both caps leave less than one of "
                            f"them between the caps of the {spec.mould_height:g} m mould")
        if ring.pebble_spacing > 2.0 * pebble_radius:
            problems.append(f"ring.pebble_spacing: must be <= 2 x pebble radius ({2 * pebble_radius:g} m) "
                            f"so neighbouring pebbles touch, got {ring.pebble_spacing:g}")


def _normalised(config: Config) -> Config:
    facets = []
    for facet in config.facets:
        length = sum(c * c for c in facet.normal) ** 0.5
        facets.append(dataclasses.replace(facet, normal=tuple(c / length for c in facet.normal)))
    return dataclasses.replace(config, facets=tuple(facets))


def load_text(text: str, overrides: tuple[str, ...] = ()) -> Config:
    """Parse and validate TOML text; raise ConfigError listing every problem."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError([f"<toml>: {err}"]) from None
    for item in overrides:
        keys, value = parse_override(item)
        try:
            apply_override(raw, keys, value)
        except (IndexError, ValueError, TypeError, AttributeError):
            raise ConfigError([f"{'.'.join(keys)}: --set cannot address this key"]) from None
    problems: list[str] = []
    config = build(Config, raw, "", problems)
    if config is not None:
        _check_whole(config, problems)
    if problems:
        raise ConfigError(problems)
    if overrides:
        text = to_toml(raw)
    return dataclasses.replace(_normalised(config), source_text=text)


def effective_toml(config: Config) -> str:
    """The config with every key resolved (defaults included), as TOML that loads back to it."""
    return to_toml(as_raw(config))


def default_config_text() -> str:
    """The embedded default case's TOML (the same text as configs/quick.toml), shipped beside this module."""
    from importlib import resources

    return resources.files("tdem.config").joinpath("default.toml").read_text()


def load(path: str | Path, overrides: tuple[str, ...] = ()) -> Config:
    """Load a TOML config file."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise ConfigError([f"<file>: cannot read {path}: {err.strerror or err}"]) from None
    except UnicodeDecodeError as err:
        raise ConfigError([f"<file>: {path} is not UTF-8 text (byte {err.start}: {err.reason}); "
                           "a config is a TOML file"]) from None
    except ValueError as err:  # e.g. a NUL byte in the path
        raise ConfigError([f"<file>: cannot read {path!r}: {err}"]) from None
    return load_text(text, overrides)
