# VECTO's generic "Class 2 rigid truck 4x2" (European Commission / TU Graz, EUPL-1.1) at the seed
# paper's 6.8 t curb mass: the default truck, exactly vlsd.truck.REFERENCE_TRUCK.
# "VECTO" below: VECTO's generic vehicle "Generic Vehicles/Declaration Mode/Class2_RigidTruck_4x2"
# (files 175kW.vfld, *.vgbx, Axle_4x2.vtlm, *.vveh; e.g. github.com/tanawadeatharva/BharatVECTO,
# a public copy of VECTO's sources) and VectoCore/VectoCore/Resources/Declaration/Wheels.csv.
# docs/trucks.md gives the same sources as a table.
name: class2-rigid
description: VECTO generic class-2 rigid truck 4x2 (N2, 11.99 t), 6.8 t curb mass  # see above
vehicle_class: vecto-class-2-rigid  # VECTO HDV group 2, rigid truck 4x2
combination: rigid         # no trailer: CVW carries the estimate in SPN 1585 and 1760

masses:
  curb_mass_kg: 6800         # the seed paper's truck (VECTO: 4,670 kg chassis + 1,900 kg body)
  max_laden_mass_kg: 11990   # VECTO: gross vehicle mass rating 11.99 t
  max_mass_kg: 40000         # plausibility bound of the simulator (not a property of the truck)
  # the paper's protocol: R_1..R_4 = curb + [0, 1..4 t], test masses curb + 0..4,000 kg
  protocol_load_kg: 4000

engine:                      # VECTO: 6.87 l, 175 kW at 2,200 rpm (175kW.vfld)
  speed_rpm:           [600, 800, 1000, 1200, 1400, 1600, 1800, 2000, 2200, 2400, 2500, 2600]
  full_load_torque_nm: [478, 666, 852, 956, 956, 956, 895, 826, 760, 649, 566, 0]  # VECTO
  motoring_torque_nm:  [-35, -43, -49, -59, -68, -77, -82, -88, -99, -107, -111, -116]  # VECTO
  idle_rpm: 600              # VECTO
  inertia_kgm2: 3.565        # VECTO
  torque_lag_s: 0.15         # assumed: first-order lag of the fuelled torque fraction
  aux_power_w: 3500          # VECTO's auxiliaries for the class, about 3.5 kW
  reference_torque_nm: 956   # J1939 SPN 544 is not published: the full-load curve's maximum

gearbox:                     # VECTO: 6-speed manual
  kind: manual               # CCVS1 carries the clutch switch
  ratios: [6.7, 3.8, 2.29, 1.48, 1.0, 0.73]            # VECTO
  efficiencies: [0.96, 0.96, 0.96, 0.96, 0.98, 0.96]   # assumed: ~2 % loss direct, ~4 % others
  inertia_kgm2: 0.3          # assumed: clutch disc and input shaft, lumped with the engine
  top_gear: 6
  shift_time_s: 2.0          # VECTO

axle:
  final_drive_ratio: 4.18                  # VECTO
  loss_input_torque_nm: [0, 1990, 4919]    # VECTO (Axle_4x2.vtlm), linear beyond the last point
  loss_nm: [38, 75.8, 134]

wheels:                      # 265/70 R19.5
  radius_m: 0.421            # VECTO Wheels.csv: d 867 mm x F 3.05 / (2 pi)
  inertia_kgm2: 6.5          # VECTO Wheels.csv, per wheel
  count: 6
  front_axle_share: 0.4      # assumed
  front_tyres: 2
  front_rrc: 0.0065          # VECTO (ISO 28580 coefficient)
  rear_tyres: 4
  rear_rrc: 0.0075           # VECTO
  iso_load_n: 20850          # VECTO: FzISO
  rrc_exponent: 0.9          # VECTO's beta

body:
  cda_m2: 4.83               # VECTO
  air_density_kgpm3: 1.188   # VECTO's constant
  gravity_mps2: 9.81         # VECTO's constant

limits:
  brake_decel_max_g: 0.6     # assumed: service brake at full input (EBS, load-compensated)
  max_speed_kmh: 90          # EU speed limiter for trucks over 3.5 t (Directive 92/6/EEC)
  limiter_band_kmh: 1.5      # assumed: fuelling falls from full to none over this band
