# Fig. 1(a): simulated UAV in a simulated forest; navigation uses the simulator's true pose.
name: sim
description: simulated vehicle and LIDAR in the 20x20 m forest, pose from the simulator
vehicle: uav1
pose_source: truth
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
    # PX4's offboard-loss timeout counts sim time: at --speed K a 1 s timeout is 1/K s of wall
    # time, shorter than a scheduling hiccup of the onboard process on a loaded machine.
    params: {vehicle: {autopilot: {offboard_loss_timeout_s: 3.0}}}
  mapper:
    host: ground
    # Map the forest's volume only (OctoMap's BBX limit): the VLP-16 would otherwise clear up
    # to 30 m of sky with every scan, millions of cells nobody flies in.
    params: {bbx_min_m: [-10.5, -10.5, -0.5], bbx_max_m: [10.5, 10.5, 5.0]}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard:
    host: onboard
    # Failsafe timeouts run on sim time, so at --speed K a scheduling hiccup of t wall seconds
    # looks K times longer; these keep the demo robust at K <= 4 on a loaded 2-core machine.
    # The hil and autonomous profiles keep the tight defaults (0.4 s hold, 2 s land).  The
    # heartbeat timeout counts wall time: the simulated autopilot shares the loaded machine
    # (or container host) and was seen to miss 3 s of beats while its process was starved
    # (a compose run in CI); 6 s, as sim-slam.
    params: {pose_hold_timeout_s: 1.0, pose_land_timeout_s: 4.0, heartbeat_timeout_s: 6.0}
