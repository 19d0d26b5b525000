# vlsd configuration: /etc/vlsd/vlsd.yaml, read by `vlsd run --config FILE`.
#
# Every key is optional; the values below are the defaults. The file is checked completely at
# start-up: an unknown key, a wrong type or a value out of range stops vlsd with one line naming
# the key (exit status 78, which the unit file tells systemd not to restart on).

bus:
  # python-can interface: socketcan on the truck (virtual for tests). Settings come from this
  # file only; /etc/can.conf, ~/.canrc and CAN_* variables are ignored.
  interface: socketcan
  channel: can0
  # bit/s, for interfaces that set it themselves. Not for socketcan: set it with
  # `ip link set can0 type can bitrate 250000` (J1939: 250000 or 500000).
  bitrate: null

j1939:
  # Preferred source address, 0..253. 128..247 is the self-configurable range.
  source_address: 128
  # true: on losing an address contest, claim a free address in 128..247.
  # false: send Cannot Claim and stay silent.
  arbitrary_address_capable: true
  # The 64-bit NAME (J1939-81) carried by the address claim; the numerically lower NAME wins
  # a contest. identity_number must be unique among units with the same manufacturer_code.
  name:
    identity_number: 0          # 0..2097151
    manufacturer_code: 0        # 0..2047
    ecu_instance: 0             # 0..7
    function_instance: 0        # 0..31
    function: 255               # 0..255
    vehicle_system: 0           # 0..127
    vehicle_system_instance: 0  # 0..15
    industry_group: 1           # 0..7; 1 = on-highway
  # Answers' bound: frames per second for answers to Requests (requested groups, NACKs,
  # Connection Aborts; 1..1000). The periodic CVW, VLSD_STATUS and DM1 are not counted: a
  # Request flood cannot silence them.
  max_frames_per_s: 20.0
  # A Request from one node for one group is answered at most once per this many seconds.
  request_interval_s: 0.1
  # Another node's mass (a load sensor's CVW, or VW axle weights) differing from ours by more
  # than this many percent of theirs sets DTC SPN 520196 FMI 2 in DM1 (0..100, above 0).
  compare_tolerance_pct: 10.0

truck:
  # The truck profile (docs/trucks.md): a shipped one, class2-rigid (VECTO class-2 rigid truck)
  # or class5-tractor (VECTO class-5 tractor with semitrailer), or the absolute path of a
  # profile file. The model must be made for it (or for its class of trucks). It gives the
  # defaults of top_gear and curb_mass_kg below; on a tractor-semitrailer CVW carries the
  # combination's mass in SPN 1760 and "not available" in SPN 1585 (powered vehicle weight).
  profile: class2-rigid
  # Highest gear (SPN 523); estimates use top-gear driving only. Must match the model's.
  # Default: the profile's.
  top_gear: 6
  # Longitudinal acceleration from VDC2 (ESC), ACCS (0.01 m/s2), or derived from wheel speed
  # (for trucks without either). Must match the model's.
  accel_source: wheel
  # Engine reference torque (SPN 544) in N*m until EC1 arrives; EC1's value wins, with a
  # warning if the two differ by more than 2 %. null: wait for EC1.
  reference_torque_nm: null
  # A state file mass below this is ignored. Default: the profile's curb mass.
  curb_mass_kg: 6800.0
  # Each signal is read from the first sender that gives it a valid value (several ECUs may
  # send one group: CCVS1 from engine and cab). Pin a group or one signal to a sender: name ->
  # source address. Groups: EEC1, EEC2, CCVS1, ETC1, ETC2, VDC2, ACCS; signals: speed_mps,
  # brake_switch, pedal_pct, engine_speed_rpm, current_gear, ... and reference_torque (EC1;
  # default: the sender of EEC1).
  sources: {}
  #   speed_mps: 0
  #   brake_switch: 0x31
  # The gate's driveline rule: manual (CCVS1 clutch switch), amt (ETC1 driveline engaged, no
  # shift), torque_converter (ETC1 lockup engaged, SPN 573, no shift) or auto (from the bus).
  gearbox: auto
  # With the driveline known, a gear that does not match the engine-to-wheel speed ratio
  # (15 % tolerance) is refused: gear ratios (first gear first), axle ratio, rolling radius.
  driveline:
    gear_ratios: null
    axle_ratio: null
    wheel_radius_m: null
  # The truck's correction, fitted by `vlsd calibrate -o FILE` on its own trips of known mass
  # (README, Calibration); null: none. Refused if fitted for another model or truck profile.
  calibration: null
  # true: told the truck is empty by a file named `empty` beside truck.calibration (e.g.
  # `touch /var/lib/vlsd/empty` while it is unloaded), fit the engine torque gain on the first
  # trip after the next loading stop at curb_mass_kg, write truck.calibration (its folder must
  # be writable: /var/lib/vlsd/truck.cal.yaml) and remove the marker.
  calibrate_when_empty: false

# Model file; null: the one packaged with vlsd for truck.profile (class2-rigid:
# vlsd/models/N4.npz; class5-tractor: vlsd/models/tractor/N4.npz). A profile file vlsd ships no
# model for needs one here.
model: null
# A model that reads the grade (N4g, or a file; it needs VDC2) for the windows `model` refuses
# on a grade; null: none. Its accelerometer offset is kept in state_file across trips.
grade_model: null

# CVW (PGN 65136) broadcast period in seconds, 0.1..60. The FMS standard uses 10.
broadcast_period_s: 1.0
# VLSD_STATUS (PGN 0xFF50) period in seconds, 0.1..60.
status_period_s: 1.0

# The last converged estimate, kept across restarts (null: keep nothing). Its folder must exist
# and be writable (the unit's StateDirectory=vlsd makes /var/lib/vlsd).
state_file: /var/lib/vlsd/state.json

aggregation:
  # Which windows may be used: pedal pressed, accelerating, pedal not let go. The acceleration
  # is the wheel speed's slope, and where the accelerometer's offset is known (a model that
  # reads the grade, or grade_model) also a + g sin(grade), what the accelerometer senses less it.
  activation:
    min_mean_pedal_pct: 0.0
    min_mean_accel_mps2: 0.15
    max_pedal_release_pct: 40.0
    # Not a window whose accelerometer senses a grade beyond this (%; .inf: never refused) for
    # a network trained on flat roads (the shipped ones); no accelerometer: not checked.
    max_grade_pct: 0.5
  # What the published mass comes from: network (the paper's: the windows' median), fit (the
  # trip fit: force against the accelerometer over the whole trip, grade and steady wind kept
  # out), or fused (the fit, and the network where the fit agrees with it).
  published_from: fused
  # fused: the network counts where it lies within agreement_sigmas of the fit's uncertainty
  # (its standard error and fit_floor_pct of the mass), once that error is within
  # agreement_max_se_pct; where both count, the network's own error is taken as at least
  # network_floor_pct of the mass. Beyond agreement_sigmas, while the fit is publishable, the
  # network's weight falls linearly to nothing over agreement_taper_sigmas more (0: the fit
  # alone at once).
  agreement_sigmas: 1.0
  agreement_max_se_pct: 3.0
  agreement_taper_sigmas: 2.0
  fit_floor_pct: 1.5
  network_floor_pct: 0.5
  # fused: while the network is taking the road's windows (its latest window used by the
  # activation rule) but has not converged, the fit alone waits for it until the fit has this
  # many seconds of the network's gate (0: it does not wait; on hills the windows are refused
  # for their grade and the fit does not wait)
  network_wait_gated_s: 20.0
  # The trip fit is published when its standard error is within max_se_pct, after min_seconds
  # of its own driving, min_gated_seconds of them through the network's gate (the lower gears'
  # seconds alone are less right than their standard error says); the accelerometer's fit once
  # it has min_accelerometer_share of the seconds (else the wheel speed's, grade not measured). speed_term: the accelerometer's fit
  # takes a term in the speed as well as the intercept, for a steady wind's share of the drag
  # (rho CdA w v), from speed_term_seconds of its driving on (a few pulls cannot tell it apart).
  # Its own gate: the network's, but in every gear whose rotating parts weigh at most
  # max_rotating_share of the profile's curb mass (the reference truck: 4th to 6th) and at
  # min_speed_kmh or more. Without an accelerometer the wheel speed's fit is used instead:
  # published within wheel_max_se_pct, and it reads only what the network's gate passed, from
  # wheel_settle_s after the gate opened. After a loading stop or a power cycle the load may
  # be the same (a long wait at the lights with the parking brake set also counts as a stop):
  # the seconds before are taken back in once the new load's own fit has min_seconds, is within
  # carry_max_se_pct and agrees with them within carry_sigmas of both standard errors, for as
  # long as it still agrees (carry_sigmas 0: every new load starts afresh; the README's "On
  # hills and in wind" has what the carry changes).
  fit:
    max_se_pct: 0.6
    wheel_max_se_pct: 1.0
    wheel_settle_s: 2.0
    min_seconds: 20
    min_gated_seconds: 10
    min_accelerometer_share: 0.5
    speed_term: true
    speed_term_seconds: 60
    max_rotating_share: 0.2
    min_speed_kmh: 30.0
    carry_sigmas: 2.0
    carry_max_se_pct: 1.0
  # Distinct windows (ending min_separation_s apart) needed before a mass is published.
  min_windows: 3
  # Windows ending this many seconds apart count as distinct (10 s windows: 10 shares no sample).
  min_separation_s: 4.0
  # Converged when the spread (robust sigma) is within this share of the estimate, in %.
  max_spread_pct: 2.0
  # Used windows kept (the most recent).
  history: 40
  # Standing still (below standstill_mps) with the parking brake set this long starts a new
  # estimate: the load may have changed.
  loading_stop_s: 60.0
  standstill_mps: 0.3

# debug, info, warning or error (`vlsd --debug run` forces debug and shows tracebacks).
log_level: info
