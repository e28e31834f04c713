"""Zenoh, in one package: the vehicle's internal state on ``tiltquad/<system id>/<topic>``.

schema      the topics and their fields (named after the vehicle's typed state), enumerations, keys
encoding    the versioned binary layout with sequence numbers, the compiled gather from the
            state, decoding, the JSON form of a recording, loss accounting (no zenoh import)
session     explicit session configs (multicast scouting off), their command-line options, and
            the subscribing helpers the recorder, monitor and router use
publisher   StatePublisher: the vehicle's topics from vehicle tasks into a sink, never stalling the loop;
            ZenohSink and ZenohPublisher put them on zenoh
Nothing outside this package imports zenoh.
"""
