"""The configuration's sections as frozen dataclasses, each default written once here.

Loading, validation and TOML output are ``jaxrace.config`` (which re-exports these).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the source and the key."""


@dataclass(frozen=True)
class VehicleConfig:
    """Limits of the car used for planning (F1TENTH defaults, NOTES.md section 3).

    Attributes:
      v_max: top speed [m/s].
      a_par: nominal longitudinal acceleration limit [m/s^2] (scaled by the map M).
      a_perp: nominal lateral acceleration limit [m/s^2] (scaled by the map M).
      wheelbase: L = lf + lr [m].
      delta_max: steering limit [rad]; kappa_max = tan(delta_max - steer_reserve) / L.
      steer_reserve: steering angle [rad] the planned curvature leaves to the tracker (0:
        the kinematic limit). A car with tyres needs more than ``atan(L kappa)``: at the grip
        limit the linear tyres' slip adds ``1/C_Sf - 1/C_Sr`` = 0.029 rad (f1tenth_gym's
        car), and a car that slid wide needs more to come back. With two 0.22 patches on
        JFR_racingv5 every crash from lap 2 on came at full lock in a 0.75-0.9 m hairpin
        planned at 99 % of the kinematic limit.
      margin: required clearance of the car's centre from the walls [m]
        (half the car width plus a safety distance).
      limits: "box" (the paper: |a_par| <= a_par and |a_perp| <= a_perp at once) or
        "ellipse" ((a_par/a_par)^2 + (a_perp/a_perp)^2 <= 1: a tyre's friction circle).
    """

    v_max: float = 10.0
    a_par: float = 5.0
    a_perp: float = 7.0
    wheelbase: float = 0.3302
    delta_max: float = 0.4189
    steer_reserve: float = 0.0
    margin: float = 0.3
    limits: str = "box"

    @property
    def kappa_max(self) -> float:
        """Largest path curvature the planner may use [1/m] (the steering less its reserve)."""
        return math.tan(self.delta_max - self.steer_reserve) / self.wheelbase

    @property
    def kappa_steer(self) -> float:
        """Largest path curvature the steering allows [1/m] (no reserve: the car's limit)."""
        return math.tan(self.delta_max) / self.wheelbase

    @property
    def combined(self) -> bool:
        """Elliptic (combined) acceleration limits instead of the paper's box."""
        return self.limits == "ellipse"


@dataclass(frozen=True)
class OptimizerConfig:
    """CMA-ES raceline optimisation settings.

    Attributes:
      n_control: number of NURBS control points.
      degree: NURBS degree (3: C2 racelines).
      n_samples: samples of u in [0, 1) used by the objective.
      popsize: CMA-ES population (0: tutorial default 4 + 3 ln D).
      sigma0: global CMA-ES step size multiplying the per-block stds below.
      std_control: initial std of the control points [m].
      std_weight: initial std of the log-weights [-].
      std_knot: initial std of the knot-spacing logits [-].
      lambda_dist: weight of the wall-clearance penalty [s/m^2].
      lambda_curv: weight of the curvature penalty [s m^2].
      generations: CMA-ES generations.
      block: generations per compiled block (progress/checkpoint granularity).
      seed: random seed.
      dense_factor: the dense re-check uses dense_factor * n_samples samples.
      polish_steps: optax gradient steps after CMA-ES (0: none).
      dtype: "float32" or "float64" for the objective.
      init: path the first curve follows: "mincurv" (minimum curvature) or "centerline".
      nlp_refine: the IPOPT polish after the optax one (``jaxrace.optimize_nlp``) splits every
        span into this many (more control points, the same curve), capped at one control
        point per ``optimize_nlp.MIN_SPACING`` m of lap; 1: the same control points; 0: no
        IPOPT polish. 4 (the default) brings the shared maps within 1 % of the minimum-time
        OCP (+0.3 to +0.9 %, against +1.2 to +2.8 % without) for 2-10 s more per run. The
        closed loop (``problem.loop_config``) runs it only at 1 or 0.
      nlp_rounds: IPOPT rounds (walls and map re-linearised at the new curve each round);
        a second round gained at most 0.004 s on the shared maps (``stage_ablation.py``).
      nlp_per_span: samples per span of the refined curve in the IPOPT polish.
    """

    n_control: int = 24
    degree: int = 3
    n_samples: int = 1000
    popsize: int = 0
    sigma0: float = 1.0
    std_control: float = 0.15
    std_weight: float = 0.05
    std_knot: float = 0.05
    lambda_dist: float = 1.0e6
    lambda_curv: float = 1.0e4
    generations: int = 300
    block: int = 50
    seed: int = 0
    dense_factor: int = 10
    polish_steps: int = 5000
    dtype: str = "float32"
    init: str = "mincurv"
    nlp_refine: int = 4
    nlp_rounds: int = 1
    nlp_per_span: int = 8


@dataclass(frozen=True)
class AdaptConfig:
    """Closed-loop adaptation settings (blame regions and the Kalman-like map update).

    Attributes:
      laps: laps driven after the static phase.
      generations_per_lap: warm CMA-ES generations on the updated map between laps.
      polish_steps: gradient-polish steps after them (0: none).
      map_resolution: constraint-map cell size [m].
      e_th: tracking-error threshold [m] between progressive and conservative updates.
      e_max: conservative errors saturate here [m] (a slide's length is not a measure of
        the missing grip).
      relative_progress: exponent r of the progressive step ``M += K e M^r`` (1: relative,
        so a cell lowered after a failure creeps back slowly; 0: the paper's additive step).
      w_plus: gain of errors below e_th [1/m] (positive: raise the limits).
      w_minus: gain of errors at or above e_th [1/m] (negative: lower the limits). -2
        (-4 before the tyre identification): the first failure at mu 0.6 then lowers a cell
        by at most K w_minus e_max = 0.4 instead of 0.8, and the loop ends 2-3 % above the
        OCP on kidney and f1_aut instead of 17-20 % (benchmarks/README.md).
      R: measurement-noise variance of the map update.
      Q: process-noise variance added at each update.
      V0: initial variance of every cell.
      crash_variance: on a lap that crashed, every cell a conservative error of that lap
        reaches has its variance raised to at least this before the update (0: off, the
        paper): a crash says the map there was wrong, whatever its confidence (by lap 10 V
        let a crash lower a cell by 0.05). 0.1 (default, V0): f1_aut medium 4 crashes, not 9.
      radius: cells within this distance [m] of a blame-region point are updated.
      M_min, M_max: bounds of the scale factors; max_region: longest blame region [m].
      extend_below: a blame region planned below this share of its acceleration limits reaches
        back one crossing more (``feedback.blame``; 0: the paper's). 0.8 (default): kidney x 8
        seeds, 0 crashes in 72 laps instead of 5 (0.6: 1), the five maps' sweep the same.
      scenario: friction scenario name or file.
      error_form: "margin" (default: w_plus * (e_th - e_hat) below e_th), "paper" (w_plus *
        e_hat) or "ramp" (above e_th 0 at e_th to the paper's at e_max); jaxrace.feedback.
      ramp_share: with "ramp", the ramp only for warnings planned below this share of the read
        circle, the paper's step for the rest (0: all; kidney crashes with it, 0.6 gains 0.1-0.5).
      spread: where conservative errors go: "corridor" (default: every cell across the
        corridor within ``radius`` along the track of a blamed point, so the next plan cannot
        dodge a lowered patch sideways) or "radius" (the paper: cells within ``radius``).
      gate_by_utilisation: scale positive errors by the share of its acceleration limits
        the reference used at each sample (``feedback.limit_utilisation``): only samples
        planned at the limit can prove that more grip is there.
      limits: acceleration-limit model of the closed loop, static phase included:
        "ellipse" (default: a tyre's combined limit, ``(a_par/A)^2 + (a_perp/B)^2 <= 1``),
        "box" (the paper's separate bounds) or "vehicle" (``vehicle.limits``). The box
        grants both limits at once (1.23x the lateral limit combined), so at grip near
        the nominal limits corners where braking and turning overlap fail without any
        tracking-error warning on the lap before; with the ellipse the error rises first.
      failure_backoff: after a lap that crashed or reached ``e_th`` anywhere, the gain of
        all later progressive steps is multiplied by this (1: off, the default; 0.5 on the
        kinematic plant; on the ST car at mu 0.9 it froze the map: f1_aut 4.2 % against 9.0 %).
      explore: the planner optimises on ``M + explore sqrt(V)`` (optimism where unsure).
      limit_map: "split" (default: a longitudinal M and a lateral M_perp per cell, each with
        its variance, every error shared by the share each limit had at the sample,
        ``feedback.limit_shares``) or "single" (the paper: one M scales a fixed 5 x 7 ellipse;
        a tyre gives a circle mu g). Split: 18 of the 20 sweep rows 0.3-3.0 points faster, 4
        crashes in 900 laps against 7 (benchmarks/README.md).
      identify_slip: after every lap, refit the friction of the MPC's tyre-slip model
        (``sim.mpc_slip_mu`` is its first value) to the poses the car was seen at
        (``jaxrace.tyre_identification``; dynamic plants only). The planner is still told
        nothing: the fit reads the car's own observed slip, as a real car's would.
      friction_cap: after a lap whose tyres were identified, no cell of the map grants
        more than the friction circle ``mu g`` of the identified mu (``loop.cap_to_friction``).
        At uniform mu 0.6 the blame lowers only the corner that failed and the next lap
        fails at the next one: f1_aut crashed 5 times in 15 laps without the cap, once with
        it (kidney 9 and 4); it costs speed there (1.7 % -> 6.5 % above the OCP) and nothing
        at high grip or with the two patches.
      cap_share: the cap grants this share of the friction circle (1: the circle itself;
        0.9 cost 3-5 points of lap time at every grip and removed no crash, 5 maps x 2 seeds).
      par_share: a split map's longitudinal channel is capped (``friction_cap``) and started
        (``friction_start``) at this share of the friction circle, its lateral channel at the
        circle (1: both; 0.85, default, kidney clean over 8 seeds). The ST car's braking is
        not bounded by grip, but braking on the circle unloads its rear past its critical speed.
      local_friction: with ``friction_cap``, where the tyres read (``tyre_identification.
        local_mu``, a quarter second's rolling median) below this fraction of the lap's
        friction, the map nodes within ``radius`` of the car get that friction circle too:
        a patch of low grip is capped after the first lap through it (0: off). With
        ``crash_cut`` 0.1 s it halves the crashes in the two 0.22 patches (5 maps x 2 seeds x
        15 laps: 27 in 150 laps against 66 in 225 without, 2-5 per run). With the old 0.5 s
        cut it read the patches only where the car survived them for half a second. The MPC's
        model at the true friction (an oracle test) crashed every lap on four of five maps.
      patch_radius: the reach [m] of ``local_friction``'s cap around a reading of a patch
        (0: ``radius``). The readings find a patch where the car drove through it; the
        rest of it, a line a metre further out, is still at the map it had, and the next
        lap's line may go there (Operngasse_9, two patches: lap 3 crashed at the exit of a
        hairpin 1 m beyond lap 2's readings, at M 0.6 where the patch holds 0.31). 1.0 m
        (default; 0.5 and 1.5 measured too, 5 maps x two patches x 2 seeds x 15 laps): no
        crash from lap 3 on there and on wall1; 1.3-1.7 points slower on f1_aut and wall1.
      read_floor: after a lap whose tyre readings found a patch (a rolling reading below
        ``local_friction`` of the fit), every map node near its readings is at least this share
        of the friction circle they read there (``cap_share`` of it), but for the nodes near a
        failure of the run, where the car reached ``e_th`` or crashed (``loop.floor_to_readings``;
        0: off, the paper, where only the blame sizes a failure). It undoes what the blame
        region and the corridor spread carried from a patch to where the car drove without
        failing (so it needs ``local_friction`` > 0). With the two 0.22 patches it took the gap to the OCP from +6.4..+21.6 % to
        +1.5..+17.8 % (5 maps x 2 seeds x 15 laps, the same crashes). Applied at uniform grip
        as well it gained 1-2 points on wall1 but made kidney at mu 1.1 crash twice.
      floor_spare: the nodes near the car's last this many seconds before a crash are spared
        the floor for the rest of the run, too [s].
      friction_start: after the first lap whose tyres were identified, if it did not crash,
        every corridor cell the blame left at or above the prior starts at this fraction of that
        friction circle (``loop.start_at_friction``; 0: off, the paper). The progressive
        step alone climbs a few per cent a lap: at mu 1.1 the loop ended 1.6-11.9 % above the
        OCP after 15 laps; from 0.8 of the circle -3.4 to +7.9 % with one crash in 225 laps
        (0.9: -4.4 to +6.6 %, but 9 crashes, 8 of them on wall1).
      start_on: which lap starts the map at ``friction_start`` (``loop.start_lap``):
        "first" (lap 1, if it did not crash) or "clean" (the first lap that did not crash: with
        two patches lap 1 and 2 crash, and "first" left the rest of the track climbing from
        the prior; 0.4-2.4 points faster on four of five maps there).
      crash_cut: the tyre readings leave out this much of a lap before a crash [s] (the
        last moments against the wall). The force balance reads a sliding car right: 0.5 s
        left out the whole patch on maps where the car crashed within half a second of
        entering it.
      error_point: the tracking error the feedback reads: "rear" (the paper's ``e_hat``, the
        rear axle's distance from the reference) or "footprint" (how far the car's
        rectangle reaches beyond its band around the reference, ``feedback.footprint_error``).
      conservative: size of the update where the car failed: "slide" (the paper's
        ``w_minus * e_hat``, saturating at e_max) or "grip" (``feedback.grip_errors``: the cell
        moves toward the grip the car executed in the last ``grip_window`` seconds before it
        failed, times ``1 - grip_safety``, and by at least ``grip_min_cut`` of M).
      warning_clearance: a warning (``e_hat`` at or above ``e_th``, not the crash) where the
        car's footprint was at least this far from every wall [m] is the tracker's, not the
        grip's: its error is held just below ``e_th`` (``feedback.open_space_warnings``; 0:
        off, the paper, where every warning lowers the map). 0.15 m (the planned line keeps
        0.145 m): 0.9-2.0 points closer to the OCP on f1_aut and wall1 at high and medium grip,
        47 crashes in 600 laps against 48 (benchmarks/README.md).
      warning_grip_share: a warning (not the crash) where the reference asked for less than
        this share of the friction circle the tyres read there (``feedback.grip_demand`` over
        the lap's tyre fit, or the patch reading where one is lower) is the tracker's, not the
        grip's: its error is held just below ``e_th`` (0: off; needs ``identify_slip``).
        0.45 (default): as close to the OCP or closer in 20 of 20 rows, the same crashes. At
        0.7 (0.5) kidney crashed on laps 8-10 (10): its warnings at 0.6-0.7 warn truly.
      a_par: the closed loop plans with this ``vehicle.a_par`` [m/s^2] (0, default: the
        vehicle's, the paper's 5, as the static optimiser). One M scales the ellipse, so at the
        cap braking gets ``a_par / a_perp`` of the circle. 5.5: 0.2-1.3 points faster in 17 of
        20 rows of the sweep, but kidney crashed braking from 10 m/s (laps 2, 8); at 6 f1_aut
        at mu 0.9 crashed 10 times in 45 laps (benchmarks/README.md).
      steer_reserve: the closed loop plans with this ``vehicle.steer_reserve`` [rad] (why: its
        docstring; the static optimiser keeps the vehicle's, 0 by default). 0.04 (default, 5
        maps x 4 scenarios x 2 seeds): 41 crashes in 600 laps instead of 47 (0.02: 45); 0.3-0.4
        points slower at high grip on f1_aut and wall1, 1.3-1.5 on JFR (benchmarks/README.md).
      sighting_pace: until the map is started from the tyres (the first clean lap with a tyre
        fit, ``start_on``; at most ``loop.SIGHTING_LAPS`` laps), the car drives its raceline at
        this share of the planned accelerations (the same path in T / sqrt(pace)): sighting
        laps whose tyre readings start the map (``friction_start``) before the car meets
        limits it was never shown; from such a lap without a crash the map learns nothing
        else (``loop.drive_and_learn``). 1: off (the paper: lap 1 at the static pace). 0.3
        (default; 5 maps x 4 scenarios x 3 seeds x 15 laps): 17 crashes in 900 laps, and on
        the seeds both ran 12 in 600 instead of 41 at 1 (most of those in laps 1-2, the static
        line at mu 0.6 or in a mu 0.22 patch); 0.5: 26 in 900 (benchmarks/README.md).
      repeat_drop: a warning is held (``loop.held_warnings.hold_repeated``) where the map was
        lowered by this share since the first warning near it and the error stayed as large
        (within -0.01..+0.03 m): lowering buys lap time there, not tracking. 0: off (on wall1
        at mu 0.9 one 0.106 m warning took 200 cells down 9 % a lap, the error the same).
        0.1: 0.2-0.5 points closer on wall1, f1_aut high a crash (benchmarks/README.md).
    """

    laps: int = 10
    generations_per_lap: int = 50
    polish_steps: int = 1500
    map_resolution: float = 0.25
    e_th: float = 0.10
    e_max: float = 0.30
    relative_progress: float = 1.0
    w_plus: float = 1.0
    w_minus: float = -2.0
    R: float = 0.05
    Q: float = 0.001
    V0: float = 0.1
    crash_variance: float = 0.1
    radius: float = 0.5
    M_min: float = 0.1
    M_max: float = 2.0
    max_region: float = 6.0
    extend_below: float = 0.8
    scenario: str = "high"
    error_form: str = "margin"
    spread: str = "corridor"
    gate_by_utilisation: bool = True
    limits: str = "ellipse"
    failure_backoff: float = 1.0
    explore: float = 0.0
    limit_map: str = "split"
    identify_slip: bool = True
    friction_cap: bool = True
    cap_share: float = 1.0
    par_share: float = 0.85
    local_friction: float = 0.7
    patch_radius: float = 1.0
    read_floor: float = 0.8
    floor_spare: float = 0.5
    friction_start: float = 0.8
    start_on: str = "clean"
    crash_cut: float = 0.1
    error_point: str = "rear"
    conservative: str = "slide"
    grip_window: float = 0.5
    grip_safety: float = 0.05
    grip_min_cut: float = 0.05
    warning_clearance: float = 0.15
    warning_grip_share: float = 0.45
    a_par: float = 0.0
    steer_reserve: float = 0.04
    sighting_pace: float = 0.3
    repeat_drop: float = 0.0
    ramp_share: float = 0.0


@dataclass(frozen=True)
class SimConfig:
    """The simulated car and its tracking controller (the planner never reads these).

    The car's wheelbase and steering limit are ``[vehicle] wheelbase`` and
    ``delta_max`` (one car); everything else about it is here.

    Attributes:
      plant: "st" (default: CommonRoad's and f1tenth_gym's dynamic single-track car with
        linear tyres, f1tenth_gym's parameters), "st_pacejka" (the same with Magic-Formula
        tyres that saturate at mu Fz) or "kinematic" (the MPC's own model with a friction
        circle: it tracks to a millimetre and errs only when it leaves the circle);
        ``jaxrace.plant``. The planner stays kinematic; the MPC too but with ``mpc_model`` "dst".
      dt: plant integration step [s] (RK4); substeps: plant steps per controller step
        (controller period ``dt * substeps``, default 20 Hz).
      lap_budget: a lap runs at most ``lap_budget`` times the static raceline's planned lap
        time (then counts as not completed).
      mpc_horizon, mpc_dt, mpc_iterations: MPC steps, their length [s], iLQR iterations per step.
      mpc_model: "ks" (kinematic, steady tyre slip) or "dst" (dynamic single track, linear tyres,
        ``vehicle.dst_dynamics``); mpc_substeps: RK4 steps per MPC step of "dst".
      q_pos, q_head, q_v: MPC weights on position [1/m^2], heading [1/rad^2], speed [s^2/m^2];
      r_da, r_ddd: on input changes; r_a, r_dd: on the inputs; w_bound: on bound violations.
        r_dd = 1e-2 (1e-4 before the ST plant): with less the MPC excites the ST car's
        fast yaw mode (kidney at mu 1.1: a crash in the 9 m/s braking zone at 2.6 cm mean error).
      mpc_slip_mu: friction at which the MPC's model knows the dynamic plant's tyres: its KS
        prediction then has their steady slip, ``1 / (mpc_slip_mu C_S g)`` rad per m/s^2 of
        lateral acceleration per axle (``vehicle.ks_dynamics``), so only the grip it does not
        know shows as tracking error; 0: plain KS (always for the kinematic plant).
      mpc_slip_heading: 1 or 0: the MPC's heading reference turned into the turn by the
        model's steady rear slip angle (``mpc.heading_reference``; 0: the path's tangent).
      mpc_load_transfer: 1 or 0: the MPC's slip model loads its axles by the reference's
        longitudinal acceleration at each stage (CoG height ``h``; ``vehicle.loaded_slip``,
        ``mpc.stage_vehicles``; 0: the static loads). 1 (default; the 60-cell sweep): 9
        crashes in 900 laps instead of 17, 1.5 points closer to the OCP at high grip on f1_aut
        and wall1 (benchmarks/README.md).
      disturbance_gain: filter gain in [0, 1] of the MPC's disturbance estimate (offset-free
        MPC: the sideways drift and yaw-rate offset the kinematic model misses,
        ``mpc.update_disturbance``; 0: the nominal model alone); disturbance_lateral,
        disturbance_yaw: 1 or 0, its two channels on or off.
      lr: distance of the rear axle from the centre of gravity [m] (lf = wheelbase - lr).
      width, length: the car's footprint [m] (a crash is the car's body touching a wall).
      delta_dot_max: steering-rate limit [rad/s]; a_max: acceleration limit [m/s^2];
      v_switch: speed above which the positive acceleration limit falls as
        a_max v_switch / v [m/s] (0: off); speed_min, speed_max: the car's speed range [m/s].
      grip_knee: demand ratio (of the friction circle) where the kinematic plant saturates.
      C_Sf, C_Sr: cornering stiffness per unit load and friction [1/rad]; h: CoG height [m];
      mass [kg]; inertia: yaw moment of inertia [kg m^2] (f1tenth_gym's car).
      tyre_C, tyre_E: Magic-Formula shape and curvature factors (B = C_S / C per axle, so
        the small-slip slope equals the linear tyre's; ``jaxrace.plant.PlantParams``).
      v_kin: below this speed [m/s] the dynamic plants use the kinematic equations.
      max_yaw_rate [rad/s], max_beta [rad]: a spin is flagged beyond these.
      delay_steps: controller steps between a command and the plant applying it (a real
        car and f1tenth_gym: 1 at 20 Hz; 0 by default because the 20 Hz MPC, one step late,
        loses the ST car braking from 9-10 m/s past its critical speed: kidney at high grip
        gains nothing then, benchmarks/README.md). delay_compensation: the MPC plans from
        the seen state predicted over the inputs still in the delay line
        (``jaxrace.sim.SimSettings.compensate``).
      reference_clock: where the MPC's horizon starts: "progress" (default: the reference's
        time at the car's closest point, ``jaxrace.sim.reference_time``) or "time" (the paper's
        ``q_ref(t)`` on the lap's clock, which chases a car that slid behind its plan: in
        JFR's 0.22 patch hairpins the dst MPC accelerated 2 m/s^2 above the plan at full lock).
      noise_pos [m], noise_heading [rad], noise_steer [rad], noise_speed [m/s]: standard
        deviations of the Gaussian noise on what the controller sees (0: exact; a real
        car: about 0.02 m, 1 deg = 0.01745 rad, 0, 0.05 m/s; at those levels the MPC, which
        has no state estimator, crashes kidney's static line at 80 % of the nominal map).
    """

    plant: str = "st"
    dt: float = 0.01
    substeps: int = 5
    lap_budget: float = 3.0
    mpc_horizon: int = 20
    mpc_dt: float = 0.05
    mpc_iterations: int = 2
    mpc_model: str = "dst"
    mpc_substeps: int = 4
    q_pos: float = 20.0
    q_head: float = 1.0
    q_v: float = 1.0
    r_da: float = 1e-3
    r_ddd: float = 1e-3
    r_a: float = 0.0
    r_dd: float = 1e-2
    w_bound: float = 1e3
    mpc_slip_mu: float = 1.0
    mpc_slip_heading: float = 1.0
    mpc_load_transfer: float = 1.0
    disturbance_gain: float = 0.0
    disturbance_lateral: float = 1.0
    disturbance_yaw: float = 1.0
    lr: float = 0.17145
    width: float = 0.31
    length: float = 0.58
    delta_dot_max: float = 3.2
    a_max: float = 9.51
    v_switch: float = 0.0
    speed_min: float = -5.0
    speed_max: float = 20.0
    grip_knee: float = 0.9
    C_Sf: float = 4.718
    C_Sr: float = 5.4562
    h: float = 0.074
    mass: float = 3.74
    inertia: float = 0.04712
    tyre_C: float = 1.5
    tyre_E: float = 0.0
    v_kin: float = 0.5
    max_yaw_rate: float = 8.0
    max_beta: float = 0.8
    delay_steps: int = 0
    delay_compensation: bool = True
    reference_clock: str = "progress"
    noise_pos: float = 0.0
    noise_heading: float = 0.0
    noise_steer: float = 0.0
    noise_speed: float = 0.0


@dataclass(frozen=True)
class Config:
    """Everything a run needs; ``Config()`` is the built-in default."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    sim: SimConfig = field(default_factory=SimConfig)
