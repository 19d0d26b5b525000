# VECTO's generic "Class 5 tractor 4x2" (N3, European Commission / TU Graz, EUPL-1.1) with VECTO's
# standard semitrailer ST1 (3 axles), long-haul axle shares: 15.7 t empty, 40 t gross combination.
# Sources, as public copies of VECTO's sources (e.g. github.com/tanawadeatharva/BharatVECTO):
#   [DECL] Generic Vehicles/Declaration Mode/Class5_Tractor_4x2/Class5_Tractor_DECL.xml
#   [VVEH] .../Class5_Tractor_4x2/Class5_Tractor.vveh     [VGBX] .../Class5_Tractor_4x2/AMT_12.vgbx
#   [VENG] .../Class5_Tractor_4x2/Engine_325kW_12.7l.veng
#   [ST1]  VectoCore/VectoCore/Resources/Declaration/Trailer/standard_trailer.csv, row ST1
#   [WHL]  VectoCore/VectoCore/Resources/Declaration/Wheels.csv
# "derived" and "assumed" mark what these files do not give. docs/trucks.md has the same table.
name: class5-tractor
description: VECTO generic class-5 tractor 4x2 with VECTO standard semitrailer ST1  # above
vehicle_class: vecto-class-5-tractor  # VECTO HDV group 5, tractor 4x2
combination: tractor-semitrailer  # CVW: the combination in SPN 1760, SPN 1585 not available

masses:
  curb_mass_kg: 15729        # [VVEH] tractor curb 8,229 kg + [ST1] semitrailer curb 7,500 kg
  max_laden_mass_kg: 40000   # [ST1] max_gcm 40,000 kg (EU Directive 96/53/EC)
  max_mass_kg: 40000         # plausibility bound of the simulator: the legal maximum
  # the paper's protocol, nested as its R_i: R_1..R_4 = curb + [0, 6/12/18/24 t] (15.7-39.7 t)
  protocol_load_kg: 24000

engine:                      # [DECL] 325 kW 12.7 l, FullLoadAndDragCurve read at its corners
  speed_rpm:           [600, 800, 1000, 1200, 1400, 1600, 1800, 2000, 2100, 2200]
  full_load_torque_nm: [1188, 1661, 2134, 2134, 2134, 1928, 1722, 1253, 1019, 0]  # [DECL]
  motoring_torque_nm:  [-138, -143, -152, -165, -187, -216.84, -244, -278, -295, -312]  # [DECL]
  idle_rpm: 600              # [VENG] IdlingSpeed
  inertia_kgm2: 5.1498       # [VENG] Inertia
  torque_lag_s: 0.15         # assumed, as for the class-2 truck
  aux_power_w: 5000          # assumed (VECTO's class-5 long-haul auxiliary tables not reproduced)
  reference_torque_nm: 2134  # J1939 SPN 544 is not published: [DECL] MaxEngineTorque 2,134 Nm

gearbox:                     # [VGBX] 12-speed AMT (GearboxType 1, no torque converter)
  kind: automated            # no clutch switch in CCVS1: ETC1/ETC2 carry the driveline state
  ratios: [14.93, 11.64, 9.02, 7.04, 5.64, 4.4, 3.39, 2.65, 2.05, 1.6, 1.28, 1.0]  # [VGBX]
  efficiencies: [0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.96, 0.98]  # assumed
  inertia_kgm2: 0.0          # [VGBX] Inertia 0.0
  top_gear: 12
  # The estimator gates 11th and 12th: measured in the simulator, the tractor pulls from about
  # 55 km/h to its 69-74 km/h upshift in 11th on the tailored WLTC (docs/evaluation-tractor.md);
  # its models are trained in both (the network sees the ratio as engine over wheel speed).
  gated_gears: [11, 12]
  shift_time_s: 1.0          # [VGBX] TracInt 1.0 s (traction interruption while shifting)

axle:
  final_drive_ratio: 2.64    # [VGBX] first entry, the axle gear (Axle_4x2_Tractor.vtlm)
  # [DECL] Axlegear TorqueLossMap at 2,112 rpm input: 123.8 Nm at 3,911.7 Nm and 278.4 Nm at
  # 11,642.1 Nm; the no-load loss is derived by extending that straight line to 0 Nm.
  loss_input_torque_nm: [0, 3911.7, 11642.1]
  loss_nm: [45.6, 123.8, 278.4]  # [DECL], the first derived

wheels:                      # tractor 315/70 R22.5 ([DECL]), semitrailer 385/65 R22.5 ([ST1])
  radius_m: 0.492            # [WHL] 315/70 R22.5: d 1,014 mm x F 3.05 / (2 pi) = 0.4922 m
  # derived: 6 tractor wheels x 14.9 kg m2 and 6 trailer wheels x 19.2 kg m2 ([WHL]), the mean
  inertia_kgm2: 17.05
  count: 12                  # [DECL] 6 tractor wheels + [ST1] 6 trailer wheels
  front_axle_share: 0.20     # [ST1] towing_axle_load_lh_1: 20 %
  front_tyres: 2             # [DECL] axle 1: single tyres
  front_rrc: 0.0055          # [DECL] axle 1 RRCDeclared
  rear_tyres: 4              # [DECL] axle 2: twin tyres, driven; carries 25 % ([ST1])
  rear_rrc: 0.0065           # [DECL] axle 2 RRCDeclared
  iso_load_n: 33350          # [DECL] FzISO
  rrc_exponent: 0.9          # VECTO's beta
  trailer_axle_share: 0.55   # [ST1] trailer_axle_load_lh: 3 x 55/3 %
  trailer_tyres: 6           # [ST1] 3 axles, twin_tyres false
  trailer_rrc: 0.0055        # assumed: the tractor's steer-tyre coefficient (not found in [ST1])
  # derived: 385/65 R22.5 load index 160 (4,500 kg) x 85 % (ISO 28580 test load) x 9.81
  trailer_iso_load_n: 37500

body:
  cda_m2: 5.3                # [DECL] DeclaredCdxA 5.30 (with ST1: [ST1] CdxA_trailer_lh 0)
  air_density_kgpm3: 1.188   # VECTO's constant
  gravity_mps2: 9.81         # VECTO's constant

limits:
  brake_decel_max_g: 0.6     # assumed, as for the class-2 truck
  max_speed_kmh: 90          # EU speed limiter for trucks over 3.5 t (Directive 92/6/EEC)
  limiter_band_kmh: 1.5      # assumed, as for the class-2 truck
