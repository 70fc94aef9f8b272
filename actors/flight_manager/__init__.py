"""The flight manager: phases of a flight, pre-arm checks, geofence, operator commands, failsafes."""
