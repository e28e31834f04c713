"""MAVLink over UDP for the emulated vehicle: the only package that knows MAVLink or NED/FRD.

core        the sans-I/O bridge: datagrams in -> vehicle calls; vehicle state -> datagrams out
handlers    what each accepted message does; commands, setpoints, param_protocol, modes: the
            message families they use; mission_protocol (one per link) and mission_items: the
            mission microservice over the vehicle's plans (firmware_sim.mission)
links       one MAVLink channel each: peers, liveness, datagrams; statustext: texts for people
telemetry   what each link streams and when; streams: the high-rate messages, compiled
udp         the thin UDP adapter, polled from a vehicle task; sitl: PX4 SITL's two links
frames      the one NED/FRD conversion (geodetic coordinates: firmware_sim.geodesy)
codec       one MAVLink 2 channel (pymavlink's generated codec), signing, missing extensions
"""

import os

# pymavlink picks its wire protocol when mavutil or a dialect is first imported: MAVLink 2
# must be chosen before that happens anywhere in the process.
os.environ["MAVLINK20"] = "1"
