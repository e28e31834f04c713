"""The ground-control example flies the paper's square path over real UDP, start to finish, and the
vehicle's own recording (its truth, over zenoh) shows that it did: every pose held at rest, the
tilted hover, the landing."""

import math

import numpy as np

from controller.rotations import euler_rpy_to_rot, quat_to_rot
from tools import gcs_demo
from tools.record import read_recording

#: The truth at rest on a pose: the demo's "arrived" (of the estimate) and the estimate's own error
#: in a hover on the sensors (docs/sensors.md: up to 0.18 m and 1.3 deg), rounded up.
AT_REST_M = gcs_demo.ARRIVED_M + 0.2
AT_REST_RAD = gcs_demo.ARRIVED_RAD + math.radians(1.5)
HELD_S = 1.5                                         # it holds each pose 2 s once arrived
ALTITUDE_M = 2.0                                     # the demo's default


def longest_hold_s(time_s, p_W_m, q_WB, target_p_W_m, target_R_WD) -> float:
    """The longest stretch [s] the vehicle stayed within the tolerances of a pose."""
    errors_rad = [math.acos(min(1.0, max(-1.0, (np.trace(target_R_WD.T @ quat_to_rot(q)) - 1.0) / 2.0)))
                  for q in q_WB]
    inside = (np.linalg.norm(p_W_m - target_p_W_m, axis=1) < AT_REST_M) & (np.array(errors_rad) < AT_REST_RAD)
    longest, start = 0.0, None
    for t, ok in zip(time_s, inside):
        if ok and start is None:
            start = t
        elif not ok and start is not None:
            longest, start = max(longest, t - start), None
    return max(longest, time_s[-1] - start) if start is not None else longest


def test_demo_flies_the_square_and_the_tilted_hover(tiltquad_launch):
    vehicle = tiltquad_launch(speed=3.0)
    assert gcs_demo.main(["--connect", vehicle.api_url, "--rtt-count", "20", "--altitude", str(ALTITUDE_M)]) == 0
    report = vehicle.stop()
    assert report.lossless, report.text()
    flight = read_recording(report.path)[1]
    truth = flight.topics["truth"]
    poses = [(np.array(p) + [0.0, 0.0, ALTITUDE_M], euler_rpy_to_rot(*rpy)) for _, p, rpy in gcs_demo.PAPER_WAYPOINTS]
    poses.append((poses[-1][0], euler_rpy_to_rot(math.radians(30.0), 0.0, 0.0)))      # V5, rolled 30 degrees
    for i, (p, R) in enumerate(poses):
        held = longest_hold_s(truth.time_s, truth.fields["p_W_m"], truth.fields["q_WB"], p, R)
        assert held >= HELD_S, (i, held)
    status = flight.topics["status"]
    assert status.fields["armed"][-1] == 0 and truth.fields["p_W_m"][-1, 2] < 0.01
    assert {"armed", "landed", "disarmed"} <= {e.kind for e in flight.events}
