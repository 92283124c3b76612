# Fig. 1(c): a real UAV in an empty mocap lab; its captured pose drives a twin in the virtual
# scene whose simulated LIDAR feeds the map. `labsim` stands in for drone + Motive without hardware;
# disable it (services.labsim.enabled=false) and point mocap/onboard at the real lab to fly for real.
name: hil
description: real drone (or labsim) tracked by OptiTrack; LIDAR simulated at the mocap pose
vehicle: uav1
pose_source: mocap
clock: wall
seed: 0
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
hosts:
  ground: {address: 127.0.0.1, description: ground station}
  onboard: {address: 127.0.0.1, description: onboard computer}
  lab: {address: 127.0.0.1, description: Motive PC / lab stand-in}
mission:
  autostart: true
  takeoff_altitude_m: 1.2
  max_duration_s: 600
services:
  labsim: {host: lab}
  mocap: {host: ground}
  world:
    host: ground
    params: {scene: lab-pillars}
  mapper: {host: ground}
  explorer: {host: ground}
  global_planner: {host: ground}
  local_planner: {host: ground}
  onboard: {host: onboard}
