# Fig. 1(b): as sim, but navigation uses the SLAM estimate; the simulator's truth stays for
# evaluation (and seeds SLAM's first pose, at hand-off, once).
name: sim-slam
description: simulated vehicle, LIDAR and IMU in the 20x20 m forest; pose from SLAM
vehicle: uav1
pose_source: estimate
clock: sim
seed: 0
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
# Pure simulation on one machine: plain TCP on loopback (flexhil demo --security mtls for TLS
# with per-service certificates and access rules).
security:
  mode: "off"
  interface: 127.0.0.1
hosts:
  ground: {address: 127.0.0.1, description: ground station}
  onboard: {address: 127.0.0.1, description: onboard computer (same machine in sim)}
mission:
  autostart: true
  takeoff_altitude_m: 1.5
  max_duration_s: 900
services:
  world:
    host: ground
    params:
      # PX4's offboard-loss timeout counts sim time (see sim.yaml).
      vehicle: {autopilot: {offboard_loss_timeout_s: 3.0}}
      # Half real time: SLAM takes ~80-100 ms a VLP-16 sweep on this loaded 2-core machine.
      speed: 0.5
      # On top of the body: the default mount (15 cm below the body origin) is under the ground
      # while the vehicle stands on it, where SLAM sees nothing but the ground's underside.
      lidar: {mount_position_m: [0.0, 0.0, 0.1]}
  slam:
    host: ground
    # pose/truth seeds the first estimate only; afterwards it is the evaluation reference.
    # The LIDAR mount is the world's; beyond 30 m the forest has nothing to register to.
    # The flat ground makes z ~50x stronger than the trunks make x and y (information ratio
    # ~0.019 at 1.5 m): below the default 0.02 SLAM pinned x, y to the IMU prediction and
    # drifted 0.4 m; the trunks do constrain them, so the bound sits lower here.
    params:
      seed_from: truth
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
    # Failsafe timeouts run on sim time (see sim.yaml); a lost estimate counts as a stale pose.
    # The heartbeat timeout counts wall time, and the autopilot beats at 1 Hz of sim time:
    # at half real time that is every 2 s of wall time, too close to the default 3 s.
    params: {pose_hold_timeout_s: 1.0, pose_land_timeout_s: 4.0, heartbeat_timeout_s: 6.0}
