# Fig. 1(b): as sim, but navigation uses the SLAM estimate; the simulator's truth stays for evaluation.
name: sim-slam
description: simulated vehicle, LIDAR and IMU; pose from SLAM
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
  ground: {address: 127.0.0.1}
  onboard: {address: 127.0.0.1}
services:
  world: {host: ground}
  slam: {host: ground}
  mapper:
    host: ground
    params: {bbx_min_m: [-10.5, -10.5, -0.5], bbx_max_m: [10.5, 10.5, 5.0]}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard: {host: onboard}
