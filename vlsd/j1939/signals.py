"""The one place where DBC signal names meet the names the rest of vlsd uses.

Each entry maps (group, DBC signal) to a signal name with its unit in the name and the factor
from the DBC's unit to that unit. Everything outside vlsd.j1939 speaks these names only. (The
network's inputs are another list: vlsd.pipeline.config.FEATURES.)
"""

from __future__ import annotations

KMH = 1.0 / 3.6  # km/h -> m/s

# group -> {DBC signal name: (our signal name, factor from DBC unit to our unit)}
SIGNAL_NAMES: dict[str, dict[str, tuple[str, float]]] = {
    "EEC1": {
        "EngTorqueMode": ("torque_mode", 1.0),
        "DriversDemandEngPercentTorque": ("demand_torque_pct", 1.0),
        "ActualEngPercentTorque": ("actual_torque_pct", 1.0),
        "EngSpeed": ("engine_speed_rpm", 1.0),
        "SrcAddrssOfCtrllngDvcForEngCtrl": ("torque_control_sa", 1.0),
    },
    "EEC2": {
        "AccelPedal1LowIdleSwitch": ("pedal_low_idle", 1.0),
        "AccelPedalPos1": ("pedal_pct", 1.0),
        "EngPercentLoadAtCurrentSpeed": ("engine_load_pct", 1.0),
    },
    "EEC3": {"NominalFrictionPercentTorque": ("friction_torque_pct", 1.0)},
    "EC1": {
        "EngSpeedAtIdlePoint1": ("idle_speed_rpm", 1.0),
        "EngPercentTorqueAtIdlePoint1": ("idle_torque_pct", 1.0),
        "EngReferenceTorque": ("reference_torque_nm", 1.0),
    },
    "CCVS1": {
        "ParkingBrakeSwitch": ("parking_brake", 1.0),
        "WheelBasedVehicleSpeed": ("speed_mps", KMH),
        "BrakeSwitch": ("brake_switch", 1.0),
        "ClutchSwitch": ("clutch_switch", 1.0),
        "CruiseCtrlStates": ("cruise_state", 1.0),
    },
    "ETC1": {
        "TransDrivelineEngaged": ("driveline_engaged", 1.0),
        "TorqueConverterLockupEngaged": ("lockup_engaged", 1.0),
        "TransShiftInProcess": ("shift_in_process", 1.0),
        "TransOutputShaftSpeed": ("output_shaft_rpm", 1.0),
        "PercentClutchSlip": ("clutch_slip_pct", 1.0),
        "TransInputShaftSpeed": ("input_shaft_rpm", 1.0),
    },
    "ETC2": {
        "TransSelectedGear": ("selected_gear", 1.0),
        "TransActualGearRatio": ("gear_ratio", 1.0),
        "TransCurrentGear": ("current_gear", 1.0),
    },
    "VDC2": {
        "LateralAcceleration": ("lateral_accel_mps2", 1.0),
        "LongitudinalAcceleration": ("accel_mps2", 1.0),
    },
    "ACCS": {
        "LateralAccelExRange": ("lateral_accel_mps2", 1.0),
        "LongitudinalAccelExRange": ("accel_mps2", 1.0),
    },
    "CVW": {
        "PoweredVehicleWeight": ("powered_vehicle_weight_kg", 1.0),
        "GrossCombinationVehicleWeight": ("gross_combination_weight_kg", 1.0),
    },
    "VW": {
        "AxleLocation": ("axle_location", 1.0),
        "AxleWeight": ("axle_weight_kg", 1.0),
        "TrailerWeight": ("trailer_weight_kg", 1.0),
        "CargoWeight": ("cargo_weight_kg", 1.0),
    },
    "VLSD_SOURCES": {
        "VlsdSrcSpeed": ("speed_mps", 1.0),
        "VlsdSrcAccel": ("accel_mps2", 1.0),
        "VlsdSrcEngineSpeed": ("engine_speed_rpm", 1.0),
        "VlsdSrcTorque": ("actual_torque_pct", 1.0),
        "VlsdSrcPedal": ("pedal_pct", 1.0),
        "VlsdSrcBrake": ("brake_switch", 1.0),
        "VlsdSrcGear": ("current_gear", 1.0),
        "VlsdSrcRefTorque": ("reference_torque", 1.0),
    },
    "VLSD_STATUS": {
        "VlsdState": ("state", 1.0),
        "VlsdMainRejection": ("main_rejection", 1.0),
        "VlsdSpread": ("spread_kg", 1.0),
        "VlsdWindowsUsed": ("windows_used", 1.0),
        "VlsdLastWindowMass": ("last_window_mass_kg", 1.0),
        "VlsdOtherMassDiff": ("other_mass_diff_pct", 1.0),
    },
}
