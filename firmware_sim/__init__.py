"""The emulated flight-controller board and the plant it flies.

Owns the fixed-rate loop, the vehicle logic, the plans it flies (mission, geofence, rally
points), the mixer, the actuator models and the multi-body plant. Knows nothing of MAVLink or
zenoh; those live at the edges.
"""
