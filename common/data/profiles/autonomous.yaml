# Fig. 1(e): fully autonomous: LIDAR packets and the autopilot's IMU only, SLAM pose; the
# simulator stands in for the sensor and the flight controller (see world below); mocap, if
# present, and the simulator's truth serve evaluation only.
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
  autostart: true
  takeoff_altitude_m: 1.5
  max_duration_s: 900
services:
  # The simulator stands in for the VLP-16 and the flight controller only, as labsim does for
  # the lab in hil: it flies the forest on the wall clock, sends the sensor's UDP data packets
  # to the lidar driver and speaks signed MAVLink to the onboard; it publishes no scan and no
  # IMU, and its pose/truth (and collision events) serve evaluation alone.  On the real
  # vehicle: enabled: false, and the onboard's connection is the flight controller's serial
  # port ("/dev/ttyUSB0,921600").
  world:
    host: ground
    params:
      mode: sim
      imu: {enabled: false}
      lidar: {output: packets, packets_host: 127.0.0.1, packets_port: 2368,
              mount_position_m: [0.0, 0.0, 0.1]}
  mocap: {host: ground, enabled: false}
  # The VLP-16 driver: packets from the sensor (its destination IP, port 2368), scans out in
  # the sensor frame; SLAM poses them.
  lidar: {host: onboard, params: {host: 127.0.0.1, port: 2368}}
  # No external reference: SLAM starts at the take-off point (the map's origin), levelled on
  # gravity; between scans the estimate is carried forward on the autopilot's IMU (50 Hz).
  slam:
    host: onboard
    params:
      seed_from: none
      predict_rate_hz: 50.0
      core: {lidar_position_body_m: [0.0, 0.0, 0.1], max_range_m: 30.0,
             min_translation_ratio: 0.008}
  mapper:
    host: ground
    # The forest's volume only (see sim.yaml); the scans come from SLAM (scan/deskewed).
    params: {bbx_min_m: [-10.5, -10.5, -0.5], bbx_max_m: [10.5, 10.5, 5.0]}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard:
    host: onboard
    # The flight controller fuses the SLAM pose and streams its IMU (HIGHRES_IMU) for SLAM.
    # No simulator contact oracle: the vehicle flies on what it senses.
    params:
      connection: "udpin:127.0.0.1:14540"
      forward_pose: true
      publish_imu: true
      collision_events: false
