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
  connect: [tcp/127.0.0.1:7447]
hosts:
  ground: {address: 127.0.0.1}
  onboard: {address: 127.0.0.1}
  lab: {address: 127.0.0.1}
mission:
  takeoff_altitude_m: 1.2
services:
  labsim: {host: lab}
  mocap: {host: ground}
  world:
    host: ground
    params: {scene: lab-pillars}
  slam: {host: ground}
  mapper: {host: ground}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard: {host: onboard}
