"""Hardware protocols spoken at flexhil's edge, each in one place for both of its ends.

``natnet`` (OptiTrack Motive's streaming protocol: parse and build) serves the mocap bridge and
the lab stand-in; ``velodyne`` (VLP-16 data packets: parse, build, assemble sweeps) serves the
``lidar`` driver and the world's simulated sensor; ``px4`` (PX4 and ArduPilot MAVLink
conventions: mode tables, the message writer) serves the simulated autopilot and the onboard
link.  No I/O library lives here beyond
pymavlink's message definitions; sockets belong to the services.
"""
