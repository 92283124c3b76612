# Fig. 1(e): no simulation at all: real sensors, SLAM pose; mocap only for evaluation.
name: autonomous
description: fully autonomous, real sensors and SLAM; mocap (if present) for evaluation only
vehicle: uav1
pose_source: estimate
clock: wall
seed: 0
zenoh:
  mode: client
  # Under security mode mtls every tcp/ endpoint is opened as tls/ (same host and port).
  connect: [tcp/127.0.0.1:7447]
# Outside pure simulation every link is mutual TLS with one certificate per service, and the
# router enforces per-service access rules (flexhil security init; created on first use).
# The router listens on tls/<interface>:<port>: set interface to the ground station's address
# on the lab network, never 0.0.0.0.
security:
  mode: mtls
  interface: 127.0.0.1
  port: 7447
hosts:
  ground: {address: 127.0.0.1}
  onboard: {address: 127.0.0.1}
# MAVLink 2 signing between the onboard and the flight controller (the lab stand-in's too): the
# key is created on first use in ~/.config/flexhil/security/<profile>/mavlink.key (mode 0600) and
# shipped to the vehicle by `flexhil deploy onboard`; docs/security.md.
mavlink_signing: {enabled: true}
mission:
  autostart: false
services:
  mocap: {host: ground, enabled: false}
  # The VLP-16 driver: packets from the sensor (its destination IP, port 2368), scans out in
  # the sensor frame; SLAM poses them.
  lidar: {host: onboard}
  # Between scans the estimate is carried forward on the autopilot's IMU (50 Hz).
  slam: {host: onboard, params: {predict_rate_hz: 50.0}}
  mapper: {host: ground}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard:
    host: onboard
    # A real flight controller on the companion computer's serial port, fusing the SLAM pose.
    # Its IMU (HIGHRES_IMU over MAVLink) goes on `imu` for SLAM.
    params: {connection: "/dev/ttyUSB0,921600", forward_pose: true, publish_imu: true}
