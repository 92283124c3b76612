# Fig. 1(d): HIL with SLAM: scans simulated at the mocap pose, real IMU, navigation on the
# SLAM estimate; mocap kept as ground truth for evaluation.
name: hil-slam
description: HIL with navigation on the SLAM estimate; mocap as ground truth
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
  lab: {address: 127.0.0.1}
# MAVLink 2 signing between the onboard and the flight controller (the lab stand-in's too): the
# key is created on first use in ~/.config/flexhil/security/<profile>/mavlink.key (mode 0600) and
# shipped to the vehicle by `flexhil deploy onboard`; docs/security.md.
mavlink_signing: {enabled: true}
mission:
  takeoff_altitude_m: 1.2
services:
  labsim:
    host: lab
    params:
      # The drone starts where the lab-pillars scene starts; PX4 fusing mocap refuses to arm
      # without it and holds, then lands, when it stops (as on the real vehicle).
      start_position_m: [-3.0, 0.0, 0.0]
      room_size_m: [8.0, 6.0, 3.0]
      vehicle:
        autopilot: {require_external_pose: true}
  mocap: {host: ground}
  world:
    host: ground
    # On top of the body: the default mount (15 cm below the body origin) is under the floor
    # while the drone stands on it, where SLAM sees nothing but the floor's underside.
    params:
      scene: lab-pillars
      lidar: {mount_position_m: [0.0, 0.0, 0.1]}
  slam:
    host: ground
    # The mocap pose seeds the first estimate, then only measures its error.  The LIDAR mount
    # is the world's; nothing lies beyond the room's 10 m diagonal to register to.
    params:
      seed_from: mocap
      core: {lidar_position_body_m: [0.0, 0.0, 0.1], max_range_m: 12.0}
      # A scan's estimate is a sweep and a registration old when it arrives (0.15-0.3 s, more
      # on a busy ground station): between scans the estimate is carried forward on the
      # autopilot's IMU and published at 50 Hz, fresh enough for the 0.4 s stale-pose hold.
      predict_rate_hz: 50.0
  mapper:
    host: ground
    # The lab's volume (8 x 6 x 3 m room): what the twin's LIDAR can see of the virtual scene.
    params: {bbx_min_m: [-4.2, -3.2, -0.3], bbx_max_m: [4.2, 3.2, 3.2]}
  explorer:
    host: ground
    # Explore the lab footprint only (8 x 6 m room, 0.5 m margin to the walls).
    params: {world_size_m: [7.0, 5.0], world_center_m: [0.0, 0.0], z_min_m: 0.8, z_max_m: 1.6}
  global_planner:
    host: ground
    params: {bounds_min_m: [-3.7, -2.7], bounds_max_m: [3.7, 2.7], z_min_m: 0.6, z_max_m: 2.0}
  local_planner: {host: ground}
  onboard:
    host: onboard
    # The autopilot fuses the mocap pose (PX4 EKF2 vision fusion), like on the real vehicle.
    # SLAM takes the flight controller's IMU (HIGHRES_IMU over MAVLink), as on the real
    # vehicle: the twin simulates no IMU.
    params:
      forward_pose: true
      publish_imu: true
      takeoff_altitude_m: 1.2
      geofence_min_m: [-3.8, -2.8, -0.5]
      geofence_max_m: [3.8, 2.8, 2.6]
