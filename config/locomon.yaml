# locomon_edge configuration: the vehicle, its sensors, the sensor network and the processing.
#
# Coordinates (SI, metres): x points toward vehicle end 1 (cab 1), y to the left when facing
# end 1, z up from the rail head. Vehicle coordinates have their origin at the carbody centre on
# rail level; bogie coordinates (used in `bogie:` below) at the bogie pivot on rail level, same axes.
# Bogies are named A (end-1 side) and B; axles are numbered 1..6 on the vehicle from end 1.
# Positions inside a bogie: `1L` = the bogie's first axle slot (nearest end 1), left side; the
# slot digit becomes the vehicle axle number in every id (bogie B: slot 1 -> axle 4).
# F / R = end-1 / end-2 side of the bogie (fixed to the vehicle, not the direction of travel).
# Element ids: <bogie>.<kind>.<position>, e.g. A.yaw_damper.L, B.primary_spring.4R.
# Channel names: <bogie>.<sensor>.<axis>, e.g. A.axlebox_1L.z.
# Values the paper (Liu & Bevan 2025, Table 1) gives are marked [T1]; all others are this
# project's engineering assumptions for a 126 t Co-Co freight locomotive, listed in docs/vehicle.md.

schema_version: 1

vehicle:
  id: loco-0001
  description: 126 t Co-Co diesel-electric locomotive, axle-hung nose-suspended traction motors
  gauge_m: 1.435
  wheel_radius_m: 0.55
  contact_semi_spacing_m: 0.7475        # half the lateral distance of the wheel-rail contact points
  bogies:
    A: {pivot_x_m: 5.6, bus: can0}
    B: {pivot_x_m: -5.6, bus: can1}

  bodies:                               # cg_m in bogie coordinates (carbody: vehicle coordinates)
    carbody:
      mass_kg: 75200
      cg_m: [0.0, 0.0, 1.90]
      inertia_kg_m2: {roll: 1.2e5, pitch: 2.4e6, yaw: 2.3e6}
    bogie_frame:
      mass_kg: 8000                     # [paper]
      cg_m: [0.0, 0.0, 0.80]
      inertia_kg_m2: {roll: 6000, pitch: 20000, yaw: 25000}   # yaw [paper]
    wheelset:
      mass_kg: 2600
      cg_m: [0.0, 0.0, 0.55]            # x is the axle's x
      inertia_kg_m2: {roll: 1500, pitch: 250, yaw: 1500}      # pitch = spin inertia
    traction_motor:
      mass_kg: 3200
      cg_m: [-0.45, 0.0, 0.55]          # x relative to its axle: all motor noses point to -x
      inertia_kg_m2: {roll: 500, pitch: 600, yaw: 600}

  bogie:
    axle_x_m: [2.1, 0.0, -2.1]          # slots 1, 2, 3; wheelbase 4.2 m [paper]
    # Element kinds. type bushing: three orthogonal springs/dampers along x, y, z between two
    # coincident points; type axial: a spring/damper along the line from point_a to point_b.
    # Per-axle values: a list of three (slots 1, 2, 3). point coordinates in bogie coordinates;
    # `axle` in a coordinate means "the axle's x plus this offset".
    elements:
      primary_spring:                   # rubber-metal primary bushing/spring at each axle box
        type: bushing
        between: [wheelset, bogie_frame]
        positions: [1L, 1R, 2L, 2R, 3L, 3R]
        point_m: {x_from_axle: 0.0, y_abs: 1.0, z: 0.55}     # dp = 1.0
        stiffness_n_per_m:
          x: [30.0e6, 30.0e6, 30.0e6]   # Kpx [T1]
          y: [10.5e6, 0.5e6, 10.5e6]    # Kpy [T1] end / middle axle
          z: [0.8e6, 0.8e6, 0.8e6]      # Kpz [T1]
        damping_n_s_per_m: {x: 0.0, y: 0.0, z: 0.0}
      primary_vertical_damper:
        type: axial
        between: [wheelset, bogie_frame]
        positions: [1L, 1R, 2L, 2R, 3L, 3R]
        point_a_m: {x_from_axle: 0.0, y_abs: 1.10, z: 0.50}
        point_b_m: {x_from_axle: 0.0, y_abs: 1.10, z: 0.90}
        damping_n_s_per_m: 20.0e3       # Cpz [T1]
      secondary_spring:                 # rubber/flexicoil secondary spring between frame and carbody
        type: bushing
        between: [bogie_frame, carbody]
        positions: [FL, FR, RL, RR]
        point_m: {x_abs: 1.2, y_abs: 1.0, z: 1.05}           # ls = 1.2, ds = 1.0
        stiffness_n_per_m: {x: 0.28e6, y: 0.28e6, z: 10.0e6} # Ksx, Ksy, Ksz [T1]
        damping_n_s_per_m: {x: 0.0, y: 0.0, z: 0.0}
      secondary_lateral_damper:
        type: axial
        between: [bogie_frame, carbody]
        positions: [F, R]
        point_a_m: {x_abs: 0.5, y: -0.40, z: 0.95}
        point_b_m: {x_abs: 0.5, y: 0.40, z: 0.95}
        damping_n_s_per_m: 75.0e3       # Csy [T1]
      yaw_damper:
        type: axial
        between: [bogie_frame, carbody]
        positions: [L, R]
        point_a_m: {x: 1.6, y_abs: 1.35, z: 0.90}            # dd = 1.35
        point_b_m: {x: 2.9, y_abs: 1.35, z: 0.90}
        damping_n_s_per_m: 150.0e3      # Csx [T1]
        blow_off_force_n: 0.0           # 0 = linear; else bilinear above this force
        blow_off_damping_ratio: 0.1     # slope beyond blow-off, as a fraction of the linear slope
      motor_link:                       # the motor's nose link to the frame
        type: axial
        between: [traction_motor, bogie_frame]
        positions: ['1', '2', '3']
        point_a_m: {x_from_axle: -0.95, y: 0.0, z: 0.60}
        point_b_m: {x_from_axle: -0.95, y: 0.0, z: 0.80}
        stiffness_n_per_m: 10.0e6       # Kmz [T1]
        damping_n_s_per_m: 16.0e3       # Cmz [T1]
      motor_bearing:                    # motor suspension bearings on the axle (not monitored)
        type: bushing
        between: [traction_motor, wheelset]
        positions: [1L, 1R, 2L, 2R, 3L, 3R]
        point_m: {x_from_axle: 0.0, y_abs: 0.50, z: 0.55}
        stiffness_n_per_m: {x: 200.0e6, y: 50.0e6, z: 200.0e6}
        damping_n_s_per_m: {x: 10.0e3, y: 10.0e3, z: 10.0e3}
        monitored: false
      traction_rod:                     # low-level traction link frame -> carbody (not monitored)
        type: axial
        between: [bogie_frame, carbody]
        positions: [C]
        point_a_m: {x: -0.6, y: 0.0, z: 0.55}
        point_b_m: {x: 0.6, y: 0.0, z: 0.55}
        stiffness_n_per_m: 20.0e6
        damping_n_s_per_m: 20.0e3
        monitored: false

# Accelerometers. Each sensor is fixed to a body; each axis is one channel measuring the
# absolute acceleration of its mounting point along that axis (plus gravity if tilted).
sensors:
  layout: recommended                   # a name under layouts: (paper, recommended or one of your own)
  layouts:
    paper: [axlebox_1L, axlebox_1R, axlebox_2L, axlebox_2R, axlebox_3L, axlebox_3R,
            motor_1, motor_2, motor_3, frame_FL, frame_RL, frame_FR, carbody_pivot]
    recommended: [axlebox_1L, axlebox_1R, axlebox_2L, axlebox_2R, axlebox_3L, axlebox_3R,
                  motor_1, motor_2, motor_3, frame_FL, frame_RL, frame_FR, carbody_pivot,
                  carbody_lateral, carbody_L, carbody_R]
  # Per-bogie sensor definitions (bogie coordinates). Order = order of the channels in the frame.
  definitions:
    axlebox_1L: {body: wheelset, axle_slot: 1, at_m: [0.0, 1.0, 0.55], axes: [z, y, x], range_g: 16}
    axlebox_1R: {body: wheelset, axle_slot: 1, at_m: [0.0, -1.0, 0.55], axes: [z, x], range_g: 16}
    axlebox_2L: {body: wheelset, axle_slot: 2, at_m: [0.0, 1.0, 0.55], axes: [z, y, x], range_g: 16}
    axlebox_2R: {body: wheelset, axle_slot: 2, at_m: [0.0, -1.0, 0.55], axes: [z, x], range_g: 16}
    axlebox_3L: {body: wheelset, axle_slot: 3, at_m: [0.0, 1.0, 0.55], axes: [z, y, x], range_g: 16}
    axlebox_3R: {body: wheelset, axle_slot: 3, at_m: [0.0, -1.0, 0.55], axes: [z, x], range_g: 16}
    motor_1: {body: traction_motor, axle_slot: 1, at_m: [-0.95, 0.0, 0.60], axes: [z], range_g: 4}
    motor_2: {body: traction_motor, axle_slot: 2, at_m: [-0.95, 0.0, 0.60], axes: [z], range_g: 4}
    motor_3: {body: traction_motor, axle_slot: 3, at_m: [-0.95, 0.0, 0.60], axes: [z], range_g: 4}
    frame_FL: {body: bogie_frame, at_m: [2.7, 1.1, 0.80], axes: [z, y], range_g: 4}
    frame_RL: {body: bogie_frame, at_m: [-2.7, 1.1, 0.80], axes: [z, y], range_g: 4}
    frame_FR: {body: bogie_frame, at_m: [2.7, -1.1, 0.80], axes: [z], range_g: 4}
    carbody_pivot: {body: carbody, at_m: [0.0, 0.0, 1.20], axes: [z], range_g: 4}
    carbody_lateral: {body: carbody, at_m: [0.0, 0.0, 1.05], axes: [y], range_g: 4}
    carbody_L: {body: carbody, at_m: [0.0, 1.0, 1.20], axes: [z], range_g: 4}
    carbody_R: {body: carbody, at_m: [0.0, -1.0, 1.20], axes: [z], range_g: 4}

# The sensor network: one concentrator and one CAN FD bus per bogie, one frame per sample tick.
can:
  dbc_file: locomon_sensors.dbc         # relative to this file; generated by tools/make_dbc.py
  sample_rate_hz: 1000
  messages: {A: BogieA_Samples, B: BogieB_Samples}

# Reference values: Table 1 (the element values above) unless a commissioning baseline exists.
reference:
  baseline_file: null                   # a JSON baseline written at commissioning, if any

# The vehicle's commissioning record (locomon_edge/vehicle.py parse_commissioning): each
# accelerometer's sensitivity from a tilt/flip test against gravity and the surveyed as-installed
# sensor positions. Applied to the channels at load; the kinematics divides by the measured gains
# and uses the surveyed points. The simulator writes the record its installation would give
# (<out>/commissioning.yaml). null: nominal gains, design positions.
commissioning:
  file: null                            # relative to this file, e.g. commissioning/<vehicle id>.yaml

# Fault detection and isolation (locomon_edge/diagnosis; docs/diagnosis.md).
# A band is a limit on r = estimate / reference (reference: the commissioning baseline where
# recorded, else Table 1) of the value the named group reads: an axle or pair average reads the
# average, so one of two yaw dampers failed reads 0.5 and one of an axle's bushings x2 reads 1.5.
# Bands are tried in order (most severe first); `fault` bands raise alarms, `watch` bands only
# show in the health report. A band is entered when r +- confidence_sigma * std is beyond it.
diagnosis:
  verdict:
    max_relative_std: 0.10              # no verdict while std / reference is above this
    min_settled_s: 5.0                  # ... or until the core has called it settled this long
    max_drift_relative: 0.02            # ... and it moved less than this x reference over those last min_settled_s
                                        #     (unless confidently in the same fault band at both ends)
    confidence_sigma: 2.0
    hysteresis: 0.05                    # leave a band only when r is this far back inside
    raise_evaluations: 3                # debounce: consecutive evaluations ...
    raise_s: 3.0                        # ... spanning at least this long
    clear_evaluations: 10
    clear_s: 30.0
  isolation:
    evidence_chi2: 25.0                 # a single-fault hypothesis must beat "no fault" by this
    ambiguity_chi2: 9.0                 # hypotheses within this of the best are named together
  tracking:                             # faults starting in service: a short-window estimate from the
    enabled: true                       # growing-memory stream (information differenced over window_s),
    window_s: 30.0                      # judged with its own std once it differs from the data before
    z_change: 5.0                       # the window by z_change std for confirm_evaluations in a row
    confirm_evaluations: 2
  gating:
    min_speed_m_s: 8.0                  # no verdicts below this speed when the speed is known
    max_longitudinal_accel_m_s2: 0.4    # hold while |dv/dt| exceeds this (traction, braking)
    hold_after_s: 10.0                  # keep holding this long after a gating condition ends
    hold_conditions: [standstill, curving, traction, braking]
  sensors:
    window_s: 1.0
    raise_windows: 2
    clear_windows: 5
    stuck_s: 0.5                        # an identical raw value this long is a stuck channel
    dead_std_m_s2: 0.002                # std below this while its peers vibrate is a dead channel
    noisy_ratio: 6.0                    # std above this times its peers' median is a noisy channel
    saturated_fraction: 0.001           # share of ticks at range that makes a channel saturated
    missing_fraction: 0.2               # share of NaN ticks (in valid frames) that makes it missing
    integrator_limit_m: 0.05            # a core integrator magnitude above this is a runaway
    residual_relative_limit: 0.08       # a channel reading this fraction off what the other channels on its
                                        # rigid body predict is inconsistent (kinematic residual; keep it
                                        # well above the sensors' scale-factor tolerance)
    gravity_m_s2: 9.80665               # self-test: a z-up channel at standstill reads +g
    gravity_tolerance_m_s2: 1.5
    min_correlation: 0.2                # self-test: left/right roll correlation needed to judge
  components:
    yaw_damper:
      damping:
        - {name: failed, below: 0.60, severity: critical, latch: true,
           advice: "Yaw damper pair below 60 % (one damper failed reads 50 %): reduce speed to the restricted
             limit for bogie hunting, report to control, replace the dampers before further service."}
        - {name: degraded, below: 0.75, severity: maintenance,
           advice: "Yaw dampers degraded: test and replace at the next depot visit."}
        - {name: seized, above: 1.60, severity: maintenance,
           advice: "Yaw damping far above nominal (seized or wrong damper): inspect at the next depot visit."}
        - {name: low, level: watch, below: 0.85, severity: advisory, advice: ""}
    secondary_lateral_damper:
      damping:
        - {name: failed, below: 0.30, severity: maintenance,
           advice: "Secondary lateral dampers failed: ride quality reduced; replace at the next depot visit."}
        - {name: degraded, below: 0.70, severity: maintenance,
           advice: "Secondary lateral damper degraded (one of two failed reads 50 %): replace at the next depot visit."}
        - {name: seized, above: 1.60, severity: maintenance,
           advice: "Secondary lateral damping far above nominal: inspect at the next depot visit."}
        - {name: low, level: watch, below: 0.85, severity: advisory, advice: ""}
    primary_vertical_damper:
      damping:
        - {name: failed, below: 0.30, severity: maintenance,
           advice: "Primary vertical damper failed: replace at the next depot visit."}
        - {name: degraded, below: 0.70, severity: maintenance,
           advice: "Primary vertical damper degraded: replace at the next depot visit."}
        - {name: seized, above: 1.60, severity: maintenance,
           advice: "Primary vertical damping far above nominal (seized damper): inspect at the next depot visit."}
        - {name: low, level: watch, below: 0.85, severity: advisory, advice: ""}
    primary_spring:
      stiffness:
        - {name: softened, below: 0.80, severity: maintenance,
           advice: "Primary spring/bushing soft (cracked or broken rubber): inspect and replace at the next depot visit."}
        - {name: stiffened, above: 1.40, severity: maintenance,
           advice: "Primary bushing stiffened (aged rubber; one of an axle's two at x2 reads 150 %): replace at the next depot visit."}
        - {name: off_nominal, level: watch, below: 0.90, severity: advisory, advice: ""}
        - {name: stiff, level: watch, above: 1.20, severity: advisory, advice: ""}
    secondary_spring:
      stiffness:
        - {name: softened, below: 0.80, severity: maintenance,
           advice: "Secondary spring soft (broken coil or rubber): inspect at the next depot visit."}
        - {name: stiffened, above: 1.40, severity: maintenance,
           advice: "Secondary spring stiffened (solid, blocked or aged rubber): inspect at the next depot visit."}
        - {name: off_nominal, level: watch, below: 0.90, severity: advisory, advice: ""}
        - {name: stiff, level: watch, above: 1.20, severity: advisory, advice: ""}
    motor_link:
      stiffness:
        - {name: softened, below: 0.80, severity: maintenance,
           advice: "Traction motor nose link soft (worn bush): inspect at the next depot visit."}
        - {name: stiffened, above: 1.40, severity: maintenance,
           advice: "Traction motor nose link stiffened: replace the link bushes at the next depot visit."}
      damping:
        - {name: degraded, below: 0.70, severity: maintenance,
           advice: "Traction motor nose link damping degraded: inspect at the next depot visit."}
        - {name: seized, above: 1.60, severity: maintenance,
           advice: "Traction motor nose link damping far above nominal: inspect at the next depot visit."}
  quantities:                           # per-quantity overrides of a kind's bands (tuned on training seeds 1-7)
    # The soft secondary shear stiffnesses are estimated only "in the same scales" (the paper): on fault-free
    # training runs the yaw module's Ksx+Ksy read 0.36-2.0 and the lateral Ksy up to 1.7, with 3-10 % std.
    # Shown in health, never an alarm; a secondary spring fault is found from its vertical stiffness.
    secondary_longitudinal_stiffness+secondary_lateral_stiffness:
      stiffness: &soft_shear
        - {name: off_nominal, level: watch, below: 0.50, severity: advisory, advice: ""}
        - {name: stiff, level: watch, above: 2.00, severity: advisory, advice: ""}
    secondary_lateral_stiffness: {stiffness: *soft_shear}
    secondary_longitudinal_stiffness: {stiffness: *soft_shear}
    # Primary vertical stiffness (soft, 0.8 MN/m) read down to 0.70 +- 0.02 on fault-free training runs at
    # 110 km/h: wider bands (a single spring x0.5 reads 0.5, x2 reads 2.0, both still found).
    primary_vertical_stiffness:
      stiffness:
        - {name: softened, below: 0.60, severity: maintenance,
           advice: "Primary spring soft (cracked or broken rubber): inspect and replace at the next depot visit."}
        - {name: stiffened, above: 1.60, severity: maintenance,
           advice: "Primary spring stiffened (aged rubber): replace at the next depot visit."}
        - {name: off_nominal, level: watch, below: 0.80, severity: advisory, advice: ""}
        - {name: stiff, level: watch, above: 1.30, severity: advisory, advice: ""}
    # Motor-link damping: only a failed damper raises an alarm. Around 110 km/h the 16.9 Hz frame-bounce /
    # motor-nose mode reaches the three axles with a phase step of 2 pi + pi/3 (2.1 m axle pitch), where the
    # three link velocities are nearly dependent (V1 - V2 + V3 ~ 0; the Cmz estimates correlate -0.85/+0.75):
    # the 1 % accelerometer scale factors then bias single Cmz by up to -0.6 without a commissioning record
    # (training seeds 1-7 at 80-120 km/h and 8-19 at 110 km/h: healthy 0.39-1.51; failed -0.21..0.28;
    # with the record healthy >= 0.74). docs/diagnosis.md, "Weak estimates".
    motor_link_vertical_damping:
      damping:
        - {name: failed, below: 0.40, severity: maintenance,
           advice: "Traction motor nose link damping failed: inspect the nose link at the next depot visit."}
        - {name: low, level: watch, below: 0.70, severity: advisory, advice: ""}
        - {name: high, level: watch, above: 1.60, severity: advisory, advice: ""}

# --- Estimation (issue 3): signal chain, estimator and the paper's three modules as data ---------
# Causal chain: accelerations -> kinematics -> band-pass + leaky trapezoid integrators, one common
# filter for every regressor and the output (see locomon_edge/dsp.py, locomon_edge/kinematics.py).
signal_chain:
  band_hz: [1.5, 25.0]                  # band-pass corners: quasi-static curving/traction and the low band where sensor errors swamp the small relative motions below, flexible modes above
  highpass_order: 3                     # Butterworth order of the high-pass skirt (>= 3 in the plain form with gravity correction)
  lowpass_order: 2
  leak_corner_hz: 0.1                   # drift control of the integrators (a common filter: does not bias theta)
  derivative_form: true                 # paper Fig. 4: regressors and output differentiated once
  gravity_correction: true              # remove g * roll/pitch seen by horizontal channels (exact, in the filtered domain)
  settle_tol: 0.01                      # chain settled when its impulse response is below this fraction of its peak
  gap_settle_s: 0.5                     # ticks gated out of the RLS after a bridged/invalid tick

# Frame plausibility (issue 8, locomon_edge/plausibility.py): a well-formed frame (valid CRC and
# counter) that physics rules out is blanked like a lost one and counted by reason.
plausibility:
  jump_factor: 12.0                     # jump: a channel moves > this x its typical tick-to-tick change ...
  min_fraction: 0.5                     # ... on at least this fraction of a bogie's channels (also: saturated)
  tau_s: 1.0                            # memory of the typical change
  floor_m_s2: 0.001                     # lower bound of the typical change
  warmup_s: 0.2                         # first ticks: only jumps of a tenth of the range count
  kinematic_residual_m_s2: 1.0          # redundant channels of a body (carbody): largest normalised residual of
                                        # the rigid fit above this marks the frame (simulated noise: max 0.08); 0 = off
  kinematic_residual_tau_s: 1.0         # memory of the residual's slow offset (sensor bias, gain x g)

estimator:
  algorithm: rls                        # rls (the paper's) | bias_compensated (errors in variables)
  forgetting_factor: 1.0                # paper: 1 (growing memory)
  theta0: zero                          # zero (paper) | reference
  p0_std_relative: 100.0                # prior std of each parameter as a multiple of its reference value
  batch_s: 1.0                          # batch length of the batch-means uncertainty (> residual correlation time)
  settle_s: null                        # null: the chain's own settling time after a (re)start
  min_used_s: 5.0                       # an estimate is "settled" after this much used data
  sensor_noise_ug_per_sqrt_hz: 100.0    # accelerometer noise density (bias compensation)
  bc_min_pivot_ratio: 0.1               # bias compensation guard (weak excitation)
  # what the data resolve, online, from each module's information (docs/estimation.md, "Near-dependence"):
  max_error_gain: 50.0                  # an equation error of 0.1 % of the output may move a value by at most 5 % of its reference
  max_variance_inflation: 100.0         # 1 / (1 - R^2) of a column on the module's others (R^2 = 0.99)
  settled_std_relative: 0.10            # settled only once the honest std is within 10 % of the reference
  tracking:                             # follow a change that starts in service (short-memory twin + change test)
    enabled: false                      # false: the paper's growing memory only
    short_memory_s: 10.0
    z_threshold: 5.0
    confirm_s: 2.0
    min_change_relative: 0.1            # ignore changes below 10 % of the reference

# The paper's modules (section 4.2) for every bogie. Column j of a module is
# X_j = sum_e g_e m_e over the parameter's elements (m_e: other body's displacement or velocity
# relative to the frame along the element, g_e: its force/moment coefficient on the output DOF);
# the paper writes it as sign * scale * D_j. scale and sign are computed from the element positions
# (scale = sum |g_e|, sign = the common sign of the g_e, else +1); the keys below are optional checks
# (a value that disagrees is refused): a new vehicle may leave them and `geometry:` out.
modules:
  geometry:                             # half-distances from the frame cg, derived from element positions (for scale checks)
    dp: {kind: primary_spring, coordinate: y}                               # primary longitudinal springs
    lp: {kind: primary_spring, coordinate: x, positions: [1L, 1R, 3L, 3R]}  # primary lateral springs, end axles
    ds: {kind: secondary_spring, coordinate: y}
    ls: {kind: secondary_spring, coordinate: x}
    dd: {kind: yaw_damper, coordinate: y}
  vertical:                             # eq. 4.2.1, Y = M_bf A_bfz
    output: {body: bogie_frame, dof: z}
    parameters:
      - {name: Kpz1, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [1L], motion: displacement, direction: z}
      - {name: Kpz2, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [1R], motion: displacement, direction: z}
      - {name: Kpz3, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [2L], motion: displacement, direction: z}
      - {name: Kpz4, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [2R], motion: displacement, direction: z}
      - {name: Kpz5, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [3L], motion: displacement, direction: z}
      - {name: Kpz6, quantity: primary_vertical_stiffness, kind: primary_spring, positions: [3R], motion: displacement, direction: z}
      - {name: Cpz1, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [1L], motion: velocity, direction: z}
      - {name: Cpz2, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [1R], motion: velocity, direction: z}
      - {name: Cpz3, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [2L], motion: velocity, direction: z}
      - {name: Cpz4, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [2R], motion: velocity, direction: z}
      - {name: Cpz5, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [3L], motion: velocity, direction: z}
      - {name: Cpz6, quantity: primary_vertical_damping, kind: primary_vertical_damper, positions: [3R], motion: velocity, direction: z}
      - {name: Ksz1, quantity: secondary_vertical_stiffness, kind: secondary_spring, positions: [FL], motion: displacement, direction: z}
      - {name: Ksz2, quantity: secondary_vertical_stiffness, kind: secondary_spring, positions: [FR], motion: displacement, direction: z}
      - {name: Ksz3, quantity: secondary_vertical_stiffness, kind: secondary_spring, positions: [RL], motion: displacement, direction: z}
      - {name: Ksz4, quantity: secondary_vertical_stiffness, kind: secondary_spring, positions: [RR], motion: displacement, direction: z}
      - {name: Kmz1, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['1'], motion: displacement, direction: z}
      - {name: Kmz2, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['2'], motion: displacement, direction: z}
      - {name: Kmz3, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['3'], motion: displacement, direction: z}
      - {name: Cmz1, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['1'], motion: velocity, direction: z}
      - {name: Cmz2, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['2'], motion: velocity, direction: z}
      - {name: Cmz3, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['3'], motion: velocity, direction: z}
  lateral:                              # eq. 4.2.2, Y = M_bf A_bfy
    output: {body: bogie_frame, dof: y}
    parameters:
      - {name: Kpy1, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [1L, 1R], motion: displacement, direction: y, scale: '2'}
      - {name: Kpy2, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [2L, 2R], motion: displacement, direction: y, scale: '2'}
      - {name: Kpy3, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [3L, 3R], motion: displacement, direction: y, scale: '2'}
      - {name: Ksy, quantity: secondary_lateral_stiffness, kind: secondary_spring, positions: [FL, FR, RL, RR], motion: displacement, direction: y, scale: '4'}
      - {name: Csy, quantity: secondary_lateral_damping, kind: secondary_lateral_damper, positions: [F, R], motion: velocity, direction: y, scale: '2'}
  yaw:                                  # eq. 4.2.3, Y = J_bfpsi alpha_bfpsi
    output: {body: bogie_frame, dof: yaw}
    parameters:
      - {name: Kpx1, quantity: primary_longitudinal_stiffness, kind: primary_spring, positions: [1L, 1R], motion: displacement, direction: x, scale: 2 dp}
      - {name: Kpx2, quantity: primary_longitudinal_stiffness, kind: primary_spring, positions: [2L, 2R], motion: displacement, direction: x, scale: 2 dp}
      - {name: Kpx3, quantity: primary_longitudinal_stiffness, kind: primary_spring, positions: [3L, 3R], motion: displacement, direction: x, scale: 2 dp}
      - {name: Kpy1, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [1L, 1R], motion: displacement, direction: y, scale: 2 lp, sign: 1}
      - {name: Kpy3, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [3L, 3R], motion: displacement, direction: y, scale: 2 lp, sign: -1}
      - {name: Ksx, quantity: secondary_longitudinal_stiffness, kind: secondary_spring, positions: [FL, FR, RL, RR], motion: displacement, direction: x, scale: 4 ds}
      - {name: Ksy, quantity: secondary_lateral_stiffness, kind: secondary_spring, positions: [FL, FR, RL, RR], motion: displacement, direction: y, scale: 4 ls}
      - {name: Csx, quantity: yaw_damping, kind: yaw_damper, positions: [L, R], motion: velocity, direction: x, scale: 2 dd}
    known:                              # not in the paper: the lateral dampers' yaw moment (x = +-0.5 m), with Csy from the lateral module
      - {name: Csy_yaw_moment, kind: secondary_lateral_damper, positions: [F, R], motion: velocity, direction: y, value: lateral.Csy}
  # Not in the paper, off by default: the lateral equation with the two secondary lateral dampers
  # apart (F and R sit at x = +-0.5 m, so their velocities differ by the frame-carbody yaw rate).
  # A failed damper reads ~0 and is named alone (simulated, A.secondary_lateral_damper.F c = 0:
  # Csy_F -0.03, Csy_R 1.03 of nominal; docs/diagnosis.md "One-sided faults"). The yaw dampers'
  # L/R split is not resolved by either layout (posterior correlation -0.98): Csx stays a pair.
  lateral_one_sided:
    enabled: false
    output: {body: bogie_frame, dof: y}
    parameters:
      - {name: Kpy1, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [1L, 1R], motion: displacement, direction: y}
      - {name: Kpy2, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [2L, 2R], motion: displacement, direction: y}
      - {name: Kpy3, quantity: primary_lateral_stiffness, kind: primary_spring, positions: [3L, 3R], motion: displacement, direction: y}
      - {name: Ksy, quantity: secondary_lateral_stiffness, kind: secondary_spring, positions: [FL, FR, RL, RR], motion: displacement, direction: y}
      - {name: Csy_F, quantity: secondary_lateral_damping, kind: secondary_lateral_damper, positions: [F], motion: velocity, direction: y}
      - {name: Csy_R, quantity: secondary_lateral_damping, kind: secondary_lateral_damper, positions: [R], motion: velocity, direction: y}
  # Not in the paper: one module per traction motor (nose-suspended: hung on its axle by the stiff
  # motor bearings, on the frame by the nose link). Moments about the axle centre line, where the
  # bearing forces pass: I_axle * alpha = I_pitch alpha + m ((cg - axle) x a_cg)_pitch
  #   = -lm * (Kmz * Dmz + Cmz * Vmz),  lm = 0.95 m (link to axle; scale '0.95', sign -1),
  # Dmz/Vmz the nose's motion relative to the frame at the link [m, m/s], Kmz [N/m], Cmz [N s/m].
  # Each motor's own equation: its link cannot mix with the other two (in `vertical` the three link
  # velocities are nearly dependent near 100 km/h). Needs the motor's mass and pitch inertia.
  # With one motor accelerometer the motor's motion at the axle comes from the wheelset through the
  # motor bearings; their compliance (the configured 200 MN/m each) is modelled (bearing_compliance,
  # default for about: axle): through the sensors Kmz within 0.8 % and Cmz within 2.4 % (docs/results/
  # accuracy.md; taken as rigid, Cmz read +2..+17 % high); a failed link damper reads ~0.
  motor_link_1:
    enabled: true
    output: {body: traction_motor, axle_slot: 1, dof: pitch, about: axle}
    parameters:
      - {name: Kmz1, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['1'], motion: displacement, direction: z, scale: '0.95', sign: -1}
      - {name: Cmz1, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['1'], motion: velocity, direction: z, scale: '0.95', sign: -1}
  motor_link_2:
    enabled: true
    output: {body: traction_motor, axle_slot: 2, dof: pitch, about: axle}
    parameters:
      - {name: Kmz2, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['2'], motion: displacement, direction: z, scale: '0.95', sign: -1}
      - {name: Cmz2, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['2'], motion: velocity, direction: z, scale: '0.95', sign: -1}
  motor_link_3:
    enabled: true
    output: {body: traction_motor, axle_slot: 3, dof: pitch, about: axle}
    parameters:
      - {name: Kmz3, quantity: motor_link_vertical_stiffness, kind: motor_link, positions: ['3'], motion: displacement, direction: z, scale: '0.95', sign: -1}
      - {name: Cmz3, quantity: motor_link_vertical_damping, kind: motor_link, positions: ['3'], motion: velocity, direction: z, scale: '0.95', sign: -1}

# The on-board daemon (`locomon-edge run`), its Zenoh link and its store-and-forward outbox.
# Parsed by locomon_edge/daemon_settings.py; every key is optional (the values shown are defaults).
daemon:
  state_dir: /var/lib/locomon-edge      # checkpoint, outbox, numba cache; `--state-dir` overrides
  max_bridge_ms: 50                     # frame gaps up to this are bridged (flagged, kept out of the RLS)
  short_gap_ms: 3                       # a lost stretch up to this is gated by itself, no gap_settle_s after it
  align_wait_ms: 20                     # a tick missing a bus's frame is emitted once that bus is 20 ms past it
  silent_ms: 1000                       # a bus silent this long no longer holds back the other bus's ticks
  block_ms: 10                          # the core runs on blocks cut on this grid of the sample clock
  publish_interval_ms: 1000             # estimates on Zenoh
  health_interval_ms: 1000              # health heartbeat, bus checks
  checkpoint_interval_s: 300            # and always on SIGTERM
  bus_timeout_ms: 2000                  # a silent bus is reported and reopened (python-can issue 1865)
  raw_window_s: 30                      # raw channels kept with each alarm ...
  raw_pre_trigger_s: 20                 # ... of which before its trigger
zenoh:
  config_file: zenoh-vehicle.json5      # relative to this file; `--zenoh-listen/--zenoh-connect` override
  key_prefix: locomon                   # keys locomon/<vehicle.id>/...
outbox:
  file: outbox.sqlite                   # in daemon.state_dir
  snapshot_interval_s: 60
  retention_days: 30                    # snapshots and depot-acknowledged alarms older than this go
  thin_after_days: 7                    # older snapshots thinned to one an hour
  max_mib: 256                          # hard cap; unacknowledged alarms are never evicted
