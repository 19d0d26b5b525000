"""What a truck is: `TruckParams` (vlsd/truck/params.py) and the truck profile files that give
one (vlsd/truck/profile.py, the shipped ones in vlsd/truck/profiles/)."""

from vlsd.truck.params import RADS_TO_RPM, REFERENCE_TRUCK, RPM_TO_RADS, TruckParams, interpolate

__all__ = ["RADS_TO_RPM", "REFERENCE_TRUCK", "RPM_TO_RADS", "TruckParams", "interpolate"]
